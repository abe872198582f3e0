"""The search API's one declaration of each setting: every SearchConfig field reaches both the command
line and the editor's request, the budgets max_iter and restarts map onto the fields they stand for,
the deprecated dcmm.edit and dcmm.warp still answer with the new objects, and decoders declare what
they offer (dcmm.models.Decoder, ModelKind)."""
from __future__ import annotations

import dataclasses
import importlib
import warnings

import numpy as np
import pytest
import torch

from dcmm.cli import build_parser
from dcmm.models import Decoder, DecoderConfig, Generator, GeneratorConfig, ManifoldDecoder, ModelKind, MotionManifold, \
    MotionManifoldConfig
from dcmm.search import BUDGETS, Key, SearchConfig, config_from_options, method_config, search_keys, search_options
from tests.test_edit import G, N, T, clip_true, spec, z_true  # noqa: F401  (the tiny seeded generator and fixtures)


def _other_value(f: dataclasses.Field):
    """A valid value of field ``f`` that is neither its default nor the paper method's."""
    option, default = f.metadata["option"], f.default
    if option.choices:
        return next(c for c in option.choices if c != default)
    if isinstance(default, bool):
        return not default
    if isinstance(default, int):
        return default + 1
    return default / 2 if default else 0.5


def _cli_args(name: str, value) -> list[str]:
    option = next(s.option for s in search_options() if s.name == name)
    if isinstance(value, bool):
        return [f"--{(option.negation or name).replace('_', '-')}"] if value != (option.negation != "") else []
    return [f"--{name.replace('_', '-')}", str(value)]


@pytest.mark.parametrize("f", dataclasses.fields(SearchConfig), ids=lambda f: f.name)
def test_every_setting_reaches_the_cli_and_the_editor_request(f):
    from dcmm.server.app import KeyposeRequest

    value = _other_value(f)
    assert value != f.default
    a = build_parser().parse_args(["keypose", "--out", "o.bvh", "--method", "paper", *_cli_args(f.name, value)])
    assert getattr(config_from_options(a.method, vars(a)), f.name) == value, "from the command line"
    negation = f.metadata["option"].negation
    body = {negation: True} if negation and value is False else {f.name: value}
    body["max_iter"] = 2000  # the editor's budget (default 300) caps every stage: here it caps none
    req = KeyposeRequest(keys=[{"clip_id": "c1", "frame": 0}], method="paper", **body)
    assert getattr(config_from_options(req.method, req.model_dump(exclude={"keys"})), f.name) == value, "from HTTP"
    # ... and not given, each is the method's own value
    assert getattr(config_from_options("paper", vars(build_parser().parse_args(["keypose", "--out", "o"]))),
                   f.name) == f.default


def test_the_editor_request_keeps_its_fields_defaults_and_limits():
    from pydantic import ValidationError

    from dcmm.server.app import KeyposeRequest

    req = KeyposeRequest(keys=[{"clip_id": "c1", "frame": 0}])
    assert (req.method, req.max_iter, req.tol, req.prior, req.weighting, req.seed, req.any_order, req.exact) == \
        ("precise", 300, 0.01, 1e-3, "normalised", 0, False, True)
    assert req.restarts is None and req.popsize is None and req.ordered is None
    for bad in ({"max_iter": 2001}, {"restarts": 9}, {"popsize": 3}, {"sigma": 0.0}, {"seed": -1},
                {"screen": 5000}, {"tol": float("nan")}, {"weighting": "cm"}, {"unknown": 1}):
        with pytest.raises(ValidationError):
            KeyposeRequest(keys=[{"clip_id": "c1", "frame": 0}], **bad)
    assert set(BUDGETS) <= set(KeyposeRequest.model_fields)


def test_budgets_stand_for_the_fields_of_the_method_in_use():
    assert method_config("restarts", restarts=2).cma_runs == 2
    fast = method_config("fast", restarts=2)
    assert (fast.gradient_starts, fast.cma_runs) == (2, 1)  # Adam starts: the method searches with Adam
    assert method_config("fast", restarts=2, gradient_starts=3).gradient_starts == 3  # the field wins
    assert method_config("paper", max_iter=2000).generations == 2000  # max_iter is the CMA-ES cap ...
    capped = method_config("precise", max_iter=20)
    assert (capped.gradient_steps, capped.detail_steps, capped.budget) == (20, 20, 40)  # ... and caps Adam steps
    assert method_config("paper", max_iter=50, generations=80).generations == 50  # a cap on a given count too
    assert method_config("paper", max_iter=50, generations=30).generations == 30
    refine = method_config("refine", max_iter=20)  # the refinement's Adam steps on z are capped too
    assert (refine.generations, refine.refine_steps, refine.budget) == (20, 20, 40)
    with pytest.raises(ValueError, match="unknown search settings"):
        method_config("paper", gradient_only=3)


def test_the_default_method_is_one_everywhere(G, spec, clip_true):
    from dcmm.search import DEFAULT_METHOD
    from dcmm.server.app import KeyposeRequest

    keys = [Key(pose=clip_true[5])]
    assert DEFAULT_METHOD == "precise"
    assert build_parser().parse_args(["keypose", "--out", "o"]).method == DEFAULT_METHOD
    assert KeyposeRequest(keys=[{"clip_id": "c1", "frame": 0}]).method == DEFAULT_METHOD
    a = search_keys(G, spec, keys)  # no config: the default method
    b = search_keys(G, spec, keys, method_config())
    assert np.array_equal(a.z, b.z) and a.iterations == b.iterations and b.detail is not None


def test_the_deprecated_edit_module_answers_with_the_new_objects():
    import dcmm.edit as edit

    for name, where in edit.MOVED.items():
        new_name = edit.RENAMED.get(name, name)
        with pytest.warns(DeprecationWarning, match=f"import {new_name} from dcmm"):
            old = getattr(edit, name)
        assert old is getattr(importlib.import_module(where), new_name)
    assert edit.RENAMED == {"decode": "decode_latents"}  # the one name that changed on the way
    with pytest.warns(DeprecationWarning, match="dcmm.search.warp"):
        from dcmm.warp import exact_motion
    from dcmm.search.warp import exact_motion as new
    assert exact_motion is new
    with pytest.raises(AttributeError):
        edit.nothing_of_that_name  # noqa: B018


def test_the_deprecated_search_config_keeps_its_old_settings(G, spec, clip_true):
    import dcmm.edit as edit

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        Old = edit.SearchConfig
    assert issubclass(Old, SearchConfig) and dataclasses.asdict(Old()) == dataclasses.asdict(SearchConfig())
    keys = [Key(pose=clip_true[4]), Key(pose=clip_true[22])]
    for old, new in ((Old(popsize=6, max_iter=12, restarts=2, seed=1),
                      SearchConfig(popsize=6, generations=12, cma_runs=2, seed=1)),
                     (Old(gradient_only=30, restarts=3, max_iter=20, detail_steps=40, seed=2),
                      SearchConfig(generations=20, gradient_steps=20, gradient_starts=3, detail_steps=20, seed=2)),
                     (Old(threads=1, seed=3), SearchConfig(seed=3))):
        assert dataclasses.asdict(old) == dataclasses.asdict(new)
    r_old = search_keys(G, spec, keys, Old(gradient_only=10, restarts=2, seed=4))
    r_new = search_keys(G, spec, keys, SearchConfig(gradient_steps=10, gradient_starts=2, seed=4))
    assert np.array_equal(r_old.z, r_new.z) and r_old.error == r_new.error
    assert dataclasses.replace(Old(max_iter=1500), seed=1).generations == 1500


def test_decoders_declare_what_they_offer(G):
    mm = ManifoldDecoder(MotionManifold(MotionManifoldConfig(frames=T, pose_dim=G.cfg.pose_dim)))
    assert isinstance(G, Decoder) and isinstance(mm, Decoder)
    assert (G.latent_dim, G.frames, G.spherical, G.detail_shape) == (N, T, True, (G.cfg.widths[3], T))
    assert (mm.latent_dim, mm.frames, mm.spherical, mm.detail_shape) == (256 * (T // 2), T, False, None)
    assert isinstance(mm.cfg, DecoderConfig) and dataclasses.is_dataclass(mm.cfg)
    with pytest.raises(ValueError, match="no detail code"):
        mm(torch.zeros(1, mm.latent_dim), detail=torch.zeros(1, 1, 1))
    from dcmm.export import OnnxGenerator

    assert OnnxGenerator.spherical and OnnxGenerator.detail_shape is None


def test_model_kind_is_an_enum_stored_by_name(G, spec, tmp_path):
    import json

    from dcmm.modelfile import LoadedModel, ModelFileError, load_model, read_metadata, save_model

    path = tmp_path / "m.safetensors"
    save_model(path, ModelKind.DCMM, G, spec, {"steps": 0})
    assert read_metadata(path)["kind"] == "dcmm"  # the file format is unchanged
    m = load_model(path)
    assert m.kind is ModelKind.DCMM and f"{m.kind}" == "dcmm" and m.identity["kind"] == "dcmm"
    assert json.dumps(m.identity["kind"]) == '"dcmm"'
    assert LoadedModel(kind="dcmm", net=G, spec=spec).kind is ModelKind.DCMM
    save_model(path, "dcmm", Generator(GeneratorConfig(latent_dim=N, frames=T, pose_dim=spec.dim,
                                                       widths=(16, 16, 8, 8, 8))), spec, {})
    meta = read_metadata(path)
    from safetensors.torch import load_file, save_file

    save_file(load_file(str(path)), str(path), metadata={"dcmm": json.dumps(meta | {"kind": "vae"})})
    with pytest.raises(ModelFileError, match="unknown model kind 'vae'"):
        load_model(path)


def test_a_time_limit_stops_the_search_with_the_best_so_far(G, spec, clip_true):
    """max_seconds: declared once in dcmm.search.config, it is --max-seconds and the request's max_seconds
    (test_every_setting_reaches_the_cli_and_the_editor_request covers it like every field)."""
    keys = [Key(pose=clip_true[4]), Key(pose=clip_true[22])]
    full = search_keys(G, spec, keys, method_config(seed=1, max_iter=20))
    cut = search_keys(G, spec, keys, method_config(seed=1, max_iter=20, max_seconds=1e-9))  # already past
    assert cut.iterations == 1 < full.iterations and cut.detail is None  # no later stage ran
    assert np.isfinite(cut.error) and cut.error >= full.error
    a = build_parser().parse_args(["keypose", "--out", "o.bvh", "--max-seconds", "30"])
    assert config_from_options(a.method, vars(a)).max_seconds == 30


def test_a_search_runs_at_the_process_thread_count_and_leaves_it(G, spec, clip_true):
    """torch's thread count is process-wide: a search that changed it would race with the server's
    other workers; it is set once per process (dcmm.cli.main), and the search only reads it."""
    from dcmm.cli import main

    before = torch.get_num_threads()
    seen = []
    try:
        torch.set_num_threads(2)
        search_keys(G, spec, [Key(pose=clip_true[5])], method_config("fast", max_iter=2),
                    callback=lambda it, err: seen.append(torch.get_num_threads()))
        assert seen and set(seen) == {2} and torch.get_num_threads() == 2
        assert main(["keypose", "--out", "/nonexistent-dir/x.bvh"]) == 2  # no keys: an error after --threads 1
        assert torch.get_num_threads() == 2  # the command gave the process's count back
    finally:
        torch.set_num_threads(before)
