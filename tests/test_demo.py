"""`make demo` (dcmm.demo.run_demo): every result written, readable, its keys met in the file; an --out that
would replace the model is refused before anything is written."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from dcmm.cli import main
from dcmm.demo import OUTPUTS
from dcmm.io.bvh import read_bvh
from dcmm.modelfile import DEFAULT_MODEL


def test_demo_writes_every_result(tmp_path, capsys):
    """The shipped model, as `make demo` runs it (one thread; about 10 s)."""
    assert main(["demo", "--out", str(tmp_path / "out")]) == 0
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted(OUTPUTS)
    paths = sorted((tmp_path / "out").glob("*.bvh"))
    assert len(paths) == 7
    for p in paths:
        motion = read_bvh(p)
        assert motion.fps == pytest.approx(30.0) and motion.num_frames >= 2 and np.isfinite(motion.values).all(), p
    page = (tmp_path / "out" / "index.html").read_text()
    assert all(p.stem in page for p in paths)
    printed = capsys.readouterr().out
    assert "keypose.bvh: keys met within" in printed and "compose_4_segments.bvh: keys met within" in printed


def test_demo_refuses_an_out_that_would_replace_its_model(tmp_path, capsys):
    shutil.copy(DEFAULT_MODEL, tmp_path / "index.html")  # a model file that happens to bear a name the demo writes
    before = (tmp_path / "index.html").read_bytes()
    assert main(["demo", "--model", str(tmp_path / "index.html"), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "would overwrite --model" in err and "choose another --out" in err, err
    assert (tmp_path / "index.html").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["index.html"]
