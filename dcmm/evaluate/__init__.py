"""Quantitative evaluation of a generator (the paper showed videos only): ``dcmm evaluate``.

Every figure for generated clips stands next to the same figure for real test windows (the floor)
and simple baselines: per-channel Gaussian noise with the training mean/std, and the Motion Manifold
decoder (Holden et al. 2016) fed Gaussian codes fitted to its encoding of the training windows.
Window distances are Euclidean over whole windows (T x D) in the normalised feature space.

Sample quality (one row per set):
- ``fd``: Frechet distance to real test windows in the feature space of an independent motion
  classifier (:mod:`dcmm.encoder`: trained on real train windows to tell content and style apart;
  never the model being judged). The real row compares two disjoint samples of test windows;
- ``nn_train``: distance of each clip to its nearest training window (memorisation: far below the
  test windows' figure = copying; far above = unrealistic);
- ``nn_other`` and ``diversity``: distance to the nearest other clip of the set, and the mean
  pairwise distance (mode collapse shows as small figures next to real data's);
- ``coverage``: fraction of real windows with a clip nearer than the real windows' own median
  nearest-neighbour distance (another real sample scores about 0.5);
- ``std_ratio``: per-channel standard deviation over real data's (1 = matched);
- ``velocity``/``acceleration``: mean absolute first/second frame differences (features);
  ``joint_speed`` (cm/s) and ``joint_jerk`` (cm/s^3): mean world-space joint speed and jerk;
- ``foot_sliding``: fraction of frames in which a planted foot skates (:func:`foot_sliding_fraction`);
  ``foot_sliding_clean`` after foot-contact clean-up.
Support (birthday paradox, Arora et al. 2018): duplicate rate against batch size, a near-duplicate
being a pair nearer than the median distance between a real window and the same motion 1/30 s later.
Key-pose search, in-betweening (LAFAN1 scores) and transition quality: see their functions.
"""
# The docstring above is also the report's glossary ("What the figures mean", :mod:`.report`).
# Modules, one per section; their public names are re-exported here:
#   config       EvalConfig, FootConfig
#   quality      the sample-quality rows (nearest_distances, foot_sliding_fraction, quality_report, ...)
#   samplers     model_sampler, manifold_sampler: clips of the judged model and of the baseline
#   support      the birthday test (shift_threshold, real_support_pool, birthday_test)
#   keypose      key-pose search (keypose_queries, keypose_section, summarise_search, ...)
#   inbetween    in-betweening with the LAFAN1 scores
#   transitions  transition_section
#   suite        run_evaluation: every section for one model
#   report       format_* (markdown) and write_report (report.md, metrics.json, plots)
from dcmm.evaluate.config import EvalConfig, FootConfig
from dcmm.evaluate.inbetween import inbetween_keyframes, inbetween_section, position_stats
from dcmm.evaluate.keypose import (key_errors_deg, keypose_methods, keypose_queries, keypose_section, search_config_for,
                                   summarise_search)
from dcmm.evaluate.quality import (RealSets, coverage, foot_sliding_fraction, joint_motion_stats, nearest_distances,
                                   quality_report, quality_rows, real_sets, set_stats, std_ratio,
                                   training_sample)
from dcmm.evaluate.report import (format_birthday, format_inbetween, format_keypose, format_report, format_rows,
                                  format_transition, write_report)
from dcmm.evaluate.samplers import manifold_sampler, model_sampler
from dcmm.evaluate.suite import run_evaluation
from dcmm.evaluate.support import birthday_test, real_support_pool, shift_threshold, support_section
from dcmm.evaluate.transitions import transition_section

__all__ = ["EvalConfig", "FootConfig", "RealSets", "birthday_test", "coverage", "foot_sliding_fraction",
           "format_birthday", "format_inbetween", "format_keypose", "format_report", "format_rows", "format_transition",
           "inbetween_keyframes", "inbetween_section", "joint_motion_stats", "key_errors_deg", "keypose_methods",
           "keypose_queries", "keypose_section", "manifold_sampler", "model_sampler", "nearest_distances",
           "position_stats", "quality_report", "quality_rows", "real_sets", "real_support_pool", "run_evaluation",
           "search_config_for", "set_stats", "shift_threshold", "std_ratio", "summarise_search", "support_section",
           "training_sample", "transition_section", "write_report"]
