"""The words ``dcmm prepare`` prints about a dataset it made: counts, the split, ranges and warnings."""
from __future__ import annotations

from dcmm.data import MIN_TRAIN_WINDOWS, MotionDataset


def _split_lines(ds: MotionDataset) -> list[str]:
    """How the split was made and whether training has enough windows, in words a user can act on."""
    s, cfg = ds.summary, ds.config
    split = s.get("split", "files")
    how = {"files": f"by file (every {cfg.test_every}th file is test)",
           "time": f"by time inside files (the last {100 * cfg.test_fraction:g} % of each take of at least "
                   f"{4 * cfg.window / cfg.fps:g} s, at least one window, is test; {s.get('takes_with_test_part', 0)} "
                   f"of {s['files']} takes have a test part)",
           "none": "none (every window trains; no test split)"}[split]
    auto = f" (chosen automatically for {s['files']} files; --split overrides)" if s.get("split_auto") else ""
    lines = [f"split: {how}{auto}"]
    if s.get("dense_auto"):
        lines.append(f"dense windows (every source frame) chosen: fewer than {cfg.dense_below} windows at stride "
                     f"{cfg.stride}; give --stride to keep sparse windows")
    if s["windows_train"] < MIN_TRAIN_WINDOWS:
        lines.append(f"warning: {s['windows_train']} training windows; below {MIN_TRAIN_WINDOWS} the GAN learns little "
                     "more than the takes themselves (README, 'Your own data'): fine-tune the shipped model "
                     "(prepare --spec-from, train --init-from) or add data")
    if split != "none" and s["windows_test"] == 0:
        lines.append("no test windows: the takes are too short to hold out their end; `dcmm evaluate` needs a test split")
    return lines


def format_summary(ds: MotionDataset) -> str:
    s = ds.summary
    lines = [
        f"files: {s['files']} ({s['files_test']} test"
        + (f", {s['files_mirrored']} of them mirror images of training takes" if s.get("files_mirrored") else "")
        + f"), skipped: {len(s['skipped'])}, "
        f"shorter than one window: {s['shorter_than_window']}",
        f"windows: {s['windows']} (train {s['windows_train']}, test {s['windows_test']}), "
        f"{ds.config.window} frames at {ds.config.fps:g} fps",
        f"pose dims: {s['pose_dims']} (of {s['pose_dims_all']}; dropped as never moving: "
        f"{', '.join(s['dropped_channels']) or 'none'})",
    ]
    lines += _split_lines(ds)
    oor = s.get("out_of_range") or {}
    if oor.get("values"):
        worst = ", ".join(f"{k} {v}" for k, v in oor["channels"].items())
        lines.append(f"outside the model's range: {oor['values']} of {oor['of']} values "
                     f"({100 * oor['values'] / oor['of']:.2f} %, largest |x| {oor['max_abs']:.2f}; most in {worst}); "
                     "kept as they are")
    for f in s["skipped"][:20]:
        lines.append(f"  skipped {f['file']}: {f['reason']}")
    diag = ds.spec.diagnostics
    if diag.get("channels"):
        lines.append("channel ranges, 0.1-99.9 percentile (degrees; file order before -> features after):")
        for name, c in diag["channels"].items():
            b = "      -         " if c["before"] is None else f"[{c['before'][0]:8.2f}, {c['before'][1]:8.2f}]"
            lines.append(f"  {name:18s} {b} -> [{c['after'][0]:8.2f}, {c['after'][1]:8.2f}]"
                         f"{'' if c['kept'] else '  dropped'}")
    return "\n".join(lines)
