"""The whole suite behind ``dcmm evaluate``: every section for one loaded model, timed, in one dict
(``metrics.json``; :func:`dcmm.evaluate.report.write_report` turns it into the report)."""
from __future__ import annotations

import contextlib
import time
from dataclasses import asdict

from dcmm.data import MotionDataset
from dcmm.evaluate.config import EvalConfig
from dcmm.evaluate.inbetween import inbetween_section
from dcmm.evaluate.keypose import keypose_methods, keypose_queries, keypose_section
from dcmm.evaluate.quality import quality_rows, real_sets
from dcmm.evaluate.samplers import manifold_sampler, model_sampler
from dcmm.evaluate.support import support_section
from dcmm.evaluate.transitions import transition_section
from dcmm.models import ModelKind

ENCODER_INFO = ("steps", "test_accuracy", "train_accuracy", "contents", "styles")  # reported with the FD


@contextlib.contextmanager
def _timed(timings: dict, key: str, log=None, label: str = ""):
    """Seconds of the block into ``timings[key]``; logged as ``label: N s`` when ``log`` is given."""
    t = time.perf_counter()
    yield
    timings[key] = time.perf_counter() - t
    if log is not None:
        log(f"{label}: {timings[key]:.0f} s")


def run_evaluation(m, ds: MotionDataset, cfg: EvalConfig | None = None, encoder=None, baseline=None,
                   progress: bool = True, log=print) -> dict:
    """All sections for loaded model ``m`` on dataset ``ds``. ``encoder``: a loaded motion-encoder
    model for the Frechet distance (None: no FD); ``baseline``: a loaded Motion Manifold model for
    the baseline rows (None: none)."""
    cfg = cfg if cfg is not None else EvalConfig()
    m.spec.check_skeleton(ds.spec.skeleton, "dataset")
    t0 = time.perf_counter()
    timings = {}
    with _timed(timings, "quality", log, "sample quality"):
        real = real_sets(ds, cfg.n, cfg.seed, cfg.train_subsample)
        sample = model_sampler(m, ds)
        generated = sample(cfg.n, cfg.seed)
        base_sample, extra = None, {}
        if baseline is not None and m.kind is not ModelKind.MOTION_MANIFOLD:
            base_sample = manifold_sampler(baseline.net, ds)
            extra["motion manifold (decoded)"] = base_sample(cfg.n, cfg.seed)
        rows = quality_rows(generated, real, ds.spec, extra, cfg.world_clips, encoder, progress)
    with _timed(timings, "birthday", log, "birthday test"):
        birthday = support_section(ds, sample, cfg, base_sample)
    with _timed(timings, "keypose", log, "key-pose search"):
        queries = keypose_queries(ds, cfg.keypose_queries, cfg.seed)
        keypose = keypose_section(keypose_methods(m, baseline), ds, queries, real.train, cfg.keypose_max_iter,
                                  cfg.seed, progress)
    with _timed(timings, "inbetween", log, "in-betweening"):
        inbetween = inbetween_section(m.generator, m.kind, ds, cfg, progress)
    with _timed(timings, "transition"):
        trans = (transition_section(m.net, ds.spec, cfg.transitions, cfg.seed, cfg.world_clips, reference=real.ref)
                 if m.kind is ModelKind.DCMM else None)
    timings["total"] = time.perf_counter() - t0
    enc_info = {k: encoder.info.get(k) for k in ENCODER_INFO} if encoder is not None else None
    return {"config": asdict(cfg), "model": {"kind": m.kind.value, **{k: m.info.get(k) for k in ("steps", "wall_hours")}},
            "rows": rows, "birthday": birthday, "keypose": keypose, "inbetween": inbetween, "transition": trans,
            "encoder": enc_info, "seconds": timings}
