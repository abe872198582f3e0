"""Inputs that used to crash, exhaust memory, read as something else or give keys no warp could meet: CLI
counts that size one batch in memory, latents with no direction or no z, keys with an empty target frame,
timelines with unknown fields, seams wider than a clip or no end of segments, takes of no frames, and a free
key landing on a timed key's frame."""
from __future__ import annotations

import json

import numpy as np
import pytest

from dcmm.cli import main
from dcmm.data import PrepareConfig, prepare
from dcmm.errors import InputError
from dcmm.generate import load_code
from dcmm.search.parse import MAX_TIMELINE_SEGMENTS, parse_key, read_timeline
from dcmm.timeline import compose
from tests.test_edit import G, N, latent, spec  # noqa: F401  (the tiny seeded generator and its fixtures)
from tests.tinydata import write_tiny_bvh_folder


@pytest.mark.parametrize("argv, flag", [
    (["sample", "--n", "10001", "--out", "o"], "--n"),
    (["keypose", "--key", "a.bvh:1", "--screen", "16385", "--out", "o.bvh"], "--screen"),
    (["keypose", "--key", "a.bvh:1", "--gradient-starts", "257", "--out", "o.bvh"], "--gradient-starts"),
    (["keypose", "--key", "a.bvh:1", "--restarts", "33", "--out", "o.bvh"], "--restarts"),
    (["keypose", "--key", "a.bvh:1", "--popsize", "513", "--out", "o.bvh"], "--popsize"),
    (["interpolate", "a", "b", "--smooth", "1e9", "--out", "o.bvh"], "--smooth"),
    (["transition", "a", "b", "--smooth", "1001", "--out", "o.bvh"], "--smooth"),
    (["transition", "a", "b", "--threads", "99999999999", "--out", "o.bvh"], "--threads"),
    (["transition", "a", "b", "--seed", "-1", "--out", "o.bvh"], "--seed"),
    (["sample", "--seed", "99999999999999999999999", "--out", "o"], "--seed"),
    (["keypose", "--key", "a.bvh:1", "--warp-fade", "1e308", "--out", "o.bvh"], "--warp-fade"),
    (["serve", "--port", "70000"], "--port"),
    (["prepare", "a.bvh", "--window", "-5", "--out", "o.safetensors"], "--window"),
    (["prepare", "a.bvh", "--window", "0", "--out", "o.safetensors"], "--window"),
    (["prepare", "a.bvh", "--stride", "-1", "--out", "o.safetensors"], "--stride"),
    (["prepare", "a.bvh", "--workers", "0", "--out", "o.safetensors"], "--workers"),
    (["evaluate", "--data", "d", "--n", "-3", "--out", "o"], "--n"),
])
def test_counts_that_size_memory_are_bounded_before_anything_runs(argv, flag, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {flag}" in err and "must be" in err
    assert list(tmp_path.iterdir()) == []  # refused before any output


def test_the_bounds_themselves_are_accepted():
    from dcmm.cli.parser import build_parser

    a = build_parser().parse_args(["keypose", "--key", "a.bvh:1", "--screen", "16384", "--gradient-starts", "256",
                                   "--out", "o.bvh"])
    assert (a.screen, a.gradient_starts) == (16384, 256)
    assert build_parser().parse_args(["sample", "--n", "10000", "--out", "o"]).n == 10000


def test_an_edge_that_would_leave_no_frames_to_extrapolate_from_is_refused(G, spec):
    from dcmm.interpolation import FinishConfig, finish_clip

    x = np.zeros((30, spec.dim))
    assert finish_clip(spec, x, FinishConfig(edge=14, smooth=0.0, pin_feet=False)).shape == x.shape
    with pytest.raises(InputError, match="at most 14"):
        finish_clip(spec, x, FinishConfig(edge=15, smooth=0.0, pin_feet=False))  # it used to be ignored


@pytest.mark.parametrize("z", [[0.0] * N, [1e308] * N])
def test_a_latent_without_a_direction_is_refused(z, tmp_path):
    path = tmp_path / "z.latent.json"
    path.write_text(json.dumps({"z": z}))
    with pytest.raises(InputError, match="length"):
        load_code(path, N)
    ok = tmp_path / "ok.latent.json"
    ok.write_text(json.dumps({"z": [1e-3] * N}))  # tiny but with a direction: the generator projects it
    assert load_code(ok, N)[0].shape == (N,)


@pytest.mark.parametrize("text", ['{"detail": null}', '[1, 2]', '{"Z": [1, 2]}'])
def test_a_latent_file_without_its_z_says_so(text, tmp_path):
    path = tmp_path / "z.latent.json"
    path.write_text(text)
    with pytest.raises(InputError, match='no "z" field') as e:
        load_code(path, N)
    assert str(path) in str(e.value)


@pytest.mark.parametrize("text, what", [
    ('{"z": [1, 2, 1' + "0" * 400 + "]}", "int too large"),
    ('{"z": ' + "[" * 100000 + "]" * 100000 + "}", "recursion"),
])
def test_a_latent_file_of_huge_or_deeply_nested_numbers_is_refused(text, what, tmp_path):
    path = tmp_path / "z.latent.json"
    path.write_text(text)
    with pytest.raises(InputError, match=what):
        load_code(path, N)


def test_pose_and_position_keys_too_large_to_measure_are_refused(spec, tmp_path):
    from dcmm.search.parse import parse_position_key

    pose = tmp_path / "p.json"
    for big in ("1e30", "1" + "0" * 400):
        pose.write_text('{"pose": [' + ", ".join([big] * spec.dim) + "]}")
        with pytest.raises(InputError, match="normalised"):
            parse_key(spec, str(pose))
    with pytest.raises(InputError, match="within"):
        parse_position_key("Hips:*:1e18,0,0")
    assert parse_position_key("Hips:*:99999,0,0").position[0] == 99999


def test_a_pose_files_joints_and_the_commands_must_agree(spec, tmp_path):
    pose = tmp_path / "p.json"
    pose.write_text(json.dumps({"pose": [0.0] * spec.dim, "joints": [spec.skeleton.names[0]]}))
    assert parse_key(spec, str(pose), [spec.skeleton.names[0]]).joints == [spec.skeleton.names[0]]
    with pytest.raises(InputError, match="give them once"):
        parse_key(spec, str(pose), ["NoSuchJoint"])


def test_a_pose_file_with_a_misspelt_or_empty_field_is_refused(spec, tmp_path):
    """{"frme": 3} made a timed key free without a word; "joints": [] read as every joint."""
    pose = tmp_path / "p.json"
    pose.write_text(json.dumps({"pose": [0.0] * spec.dim, "frme": 3}))
    with pytest.raises(InputError, match=r"p\.json: unknown field\(s\) 'frme'; the fields are pose, frame, joints"):
        parse_key(spec, str(pose))
    pose.write_text(json.dumps({"pose": [0.0] * spec.dim, "joints": []}))
    with pytest.raises(InputError, match="non-empty list of joint names"):
        parse_key(spec, str(pose))
    pose.write_text(json.dumps({"pose": [0.0] * spec.dim, "frame": 3}))
    assert parse_key(spec, str(pose)).frame == 3


def test_json_inputs_are_read_only_up_to_their_bound(tmp_path, monkeypatch):
    import dcmm.io.files as files

    monkeypatch.setattr(files, "MAX_JSON_BYTES", 64)
    big = tmp_path / "big.latent.json"
    big.write_text(json.dumps({"z": [1.0] * 40}))
    with pytest.raises(InputError, match="larger than"):
        load_code(big, 40)
    with pytest.raises(InputError, match="larger than"):
        read_timeline(big)
    with pytest.raises(InputError, match="larger than"):
        load_code("/dev/zero", N)  # a device is read no further than the bound


def test_a_key_with_an_empty_target_frame_is_refused(spec):
    with pytest.raises(InputError, match="target frame after '@'"):
        parse_key(spec, "walk.bvh:5@")  # refused before the file is read


TIMELINES_REFUSED = [
    ({"mdoe": "transitions", "segments": [{"latent": "a.json"}]}, "'mdoe'"),
    ({"segments": [{"latent": "a.json", "hodl": True}]}, "'hodl'"),
    ({"segments": [{"keys": ["c.bvh:3"], "seed": 1}]}, "'seed'"),
    ({"mode": "transitions", "overlap": -5, "segments": [{"latent": "a.json"}]}, "overlap"),
    ({"segments": [{"latent": "a.json"}] * (MAX_TIMELINE_SEGMENTS + 1)}, "at most"),
    ({"segments": [{"keys": ["p.json"] * 65}]}, "at most 64"),
    ({"mode": "transitions", "overlap": 999999, "segments": [{"latent": "a.json"}]}, "without one"),
    ({"overlap": 0, "segments": [{"latent": "a.json"}]}, "overlap' must be a whole number of frames >= 1"),
    ({"mode": "transitions", "via": "paper", "overlap": -1, "segments": [{"latent": "a.json"}]}, ">= 0"),
    ({"segments": [{"latent": "a.json", "keys": ["c.bvh:3"]}]}, "not both"),
    ({"segments": [{"latent": ""}]}, "'latent' must be a latent file name"),
    ({"segments": [{"latent": "a.json", "joints": ["Hand_R"]}]}, "a 'latent' segment has no keys"),
    ({"segments": [{"keys": ["c.bvh:3"], "joints": []}]}, "at least one joint"),
    ({"via": "bogus", "segments": [{"latent": "a.json"}]}, "via must be 'search' or 'paper'"),
    ({"via": "paper", "segments": [{"latent": "a.json"}]}, "'via' chooses how mode 'transitions'"),
]


def test_the_papers_transitions_may_cut_without_an_overlap(tmp_path):
    path = tmp_path / "t.json"
    path.write_text(json.dumps({"mode": "transitions", "via": "paper", "overlap": 0, "segments": [{"latent": "a.json"}]}))
    assert read_timeline(path)["overlap"] == 0


@pytest.mark.parametrize("timeline, what", TIMELINES_REFUSED)
def test_timelines_with_unknown_fields_or_a_negative_overlap_are_refused(timeline, what, tmp_path):
    path = tmp_path / "t.json"
    path.write_text(json.dumps(timeline))
    with pytest.raises(InputError, match=what) as e:
        read_timeline(path)
    assert str(path) in str(e.value)


def test_a_paper_timeline_refuses_seams_wider_than_a_clip(G):
    zs = [latent(1), latent(2), latent(3)]
    T = G.cfg.frames
    assert len(compose(G, zs, overlap=T - 1)) > 0
    with pytest.raises(InputError, match="overlap"):
        compose(G, zs, overlap=T)


def test_prepare_skips_a_take_of_no_frames(tmp_path):
    folder = tmp_path / "bvh"
    first = write_tiny_bvh_folder(folder, 6)[0]
    hierarchy = first.read_text().split("MOTION")[0]  # the same skeleton, no frames
    (folder / "dataset-2_walk_normal_999.bvh").write_text(hierarchy + "MOTION\nFrames: 0\nFrame Time: 0.0333333\n")
    ds = prepare([folder], PrepareConfig(split="files", dense_below=0), progress=False, workers=1)
    skipped = {s["file"]: s["reason"] for s in ds.summary["skipped"]}
    assert any(name.endswith("_999.bvh") and "no frames" in why for name, why in skipped.items())
    assert len(ds.files) == 6


def test_an_ordered_free_key_never_lands_on_a_timed_keys_frame(G, spec):
    import torch

    from dcmm.search import Key, KeyObjective, channel_weights

    z = torch.tensor(latent(3), dtype=torch.float32)[None]
    clip = G(z)[0].detach().numpy()
    timed = Key(pose=clip[5], frame=5, label="timed")
    w = channel_weights(spec, "normalised")
    for ordered, lands in ((False, 5), (True, None)):  # the paper's objective: its nearest frame, the timed one's
        free = Key(pose=clip[5], label="free")  # the same pose, wanted anywhere: its nearest frame is 5
        obj = KeyObjective(G, [timed, free], w, 0.0, ordered=ordered)
        frames = obj.landing(obj.distances(G(z)))[1][0].tolist()
        assert frames[0] == 5
        assert frames[1] == 5 if lands == 5 else frames[1] != 5
    part = np.zeros(spec.dim)
    part[0] = 1.0  # a free key on one channel the timed key does not count may share its frame
    other = np.ones(spec.dim)
    other[0] = 0.0
    obj = KeyObjective(G, [Key(pose=clip[5], frame=5, mask=other), Key(pose=clip[5], mask=part)], w, 0.0,
                       ordered=True)
    assert obj.landing(obj.distances(G(z)))[1][0].tolist() == [5, 5]


def test_a_search_whose_every_error_overflows_says_so(G, spec):
    from dcmm.search import Key, method_config, search_keys

    key = Key(pose=None, joint=spec.skeleton.names[0], position=np.array([9e4, 0.0, 0.0]), label="far")
    cfg = method_config("fast", max_iter=2, screen=4, position_weight=1e38, seed=0)
    with pytest.raises(InputError, match="finite key error"):
        search_keys(G, spec, [key], cfg)  # it used to fail on a None latent (TypeError)


def test_too_many_keys_for_one_search_are_refused(G, spec):
    from dcmm.search import Key, KeyObjective, channel_weights
    from dcmm.search.objective import MAX_KEYS

    keys = [Key(pose=np.zeros(spec.dim), label=str(i)) for i in range(max(MAX_KEYS, G.frames) + 1)]
    with pytest.raises(InputError, match="at most"):
        KeyObjective(G, keys, channel_weights(spec, "normalised"), 0.0)


def test_an_out_folder_that_is_a_file_is_named_without_errno(tmp_path, capsys):
    (tmp_path / "f").write_text("a file")
    for out, says in ((tmp_path / "f", "exists and is not a folder"), (tmp_path / "f" / "sub", "Not a directory")):
        assert main(["sample", "--n", "1", "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"dcmm sample: error: {out}: {says}"), err
        assert "Errno" not in err
    assert (tmp_path / "f").read_text() == "a file"


def test_read_small_text_takes_exactly_its_bound_and_refuses_one_byte_more(tmp_path):
    from dcmm.io.files import read_small_text

    (tmp_path / "at.json").write_bytes(b"x" * 10)
    (tmp_path / "over.json").write_bytes(b"x" * 11)
    assert read_small_text(tmp_path / "at.json", "pose", most=10) == "x" * 10
    with pytest.raises(InputError, match="over.json: larger than"):
        read_small_text(tmp_path / "over.json", "pose", most=10)
    assert read_small_text(tmp_path / "over.json", "pose") == "x" * 11  # the default bound: 64 MB
    with pytest.raises(InputError, match=r"^/dev/zero: larger than 64 MB; not a latent file$"):
        read_small_text("/dev/zero", "latent")  # read no further than the bound, and the bound in MB
