"""``python -m dcmm.cli``: the ``dcmm`` command."""
import sys

from dcmm.cli import main

sys.exit(main())
