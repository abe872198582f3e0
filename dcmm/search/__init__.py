"""Key-pose search (paper section 4.2): one public API that the CLI, the editor, the evaluation and
the benchmarks call.

    keys       :class:`Key`, :class:`Segment`, :func:`key_from_motion`       (dcmm.search.keys)
    parsing    :func:`parse_key`, :func:`parse_position_key`, :func:`load_timeline`  (dcmm.search.parse)
    settings   :class:`SearchConfig`, :data:`METHODS`, :func:`method_config`  (dcmm.search.config)
    objective  :class:`KeyObjective`, :func:`ordered_landing`                 (dcmm.search.objective)
    optimisers CMA-ES, Adam on z, Adam on the detail code                    (dcmm.search.optimise)
    the search :func:`search_keys` -> :class:`SearchResult`                   (dcmm.search.run)
    exact keys the warp of a result onto its keys                            (dcmm.search.warp)

Latent paths (slerp, interpolation, the paper's transition) are :mod:`dcmm.paths`; timelines
(compose) are :mod:`dcmm.timeline`.

Threads: a search is a long series of small convolutions, fastest on one torch thread; the CLI sets one
(``--threads``), a script should call ``torch.set_num_threads(1)`` itself. Measured on a 2-core AVX2 machine
with a training process on the other core: ``make demo``'s searches took 12 s on one thread and 279 s on
torch's default two (the second thread waits on a busy core at every operation).
"""
from __future__ import annotations

from dcmm.search.config import (BUDGETS, DEFAULT_METHOD, METHODS, Option, OptionSpec, SearchConfig,
                                config_from_options, method_config, search_options)
from dcmm.search.keys import Key, Segment, key_from_motion
from dcmm.search.objective import (KeyObjective, channel_weights, check_key_order, check_timed_keys, free_key_ties, ordered_landing,
                                   pose_error_deg)
from dcmm.search.parse import (Timeline, load_model_code, load_timeline, parse_key, parse_position_key, read_json,
                               read_timeline)
from dcmm.search.run import SearchResult, search_keys

__all__ = ["BUDGETS", "DEFAULT_METHOD", "METHODS", "Key", "KeyObjective", "Option", "OptionSpec", "SearchConfig",
           "SearchResult", "Segment", "Timeline", "channel_weights", "check_key_order", "check_timed_keys", "free_key_ties", "config_from_options", "key_from_motion",
           "load_model_code", "load_timeline", "method_config", "ordered_landing", "parse_key", "parse_position_key",
           "pose_error_deg", "read_json", "read_timeline", "search_keys", "search_options"]
