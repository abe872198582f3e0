"""ONNX export: parity with PyTorch at several batch sizes, and the CLI."""
import subprocess
import sys

import numpy as np
import pytest
import torch

from dcmm.export import export_onnx, onnx_session, run_onnx
from dcmm.modelfile import load_model, save_model
from dcmm.models import Generator, GeneratorConfig
from tests.tinydata import tiny_dataset


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("onnx")
    ds = tiny_dataset(tmp)
    torch.manual_seed(0)
    G = Generator(GeneratorConfig(latent_dim=12, pose_dim=ds.spec.dim, widths=(32, 32, 16, 16, 16)))
    save_model(tmp / "m.safetensors", "dcmm", G, ds.spec, {"steps": 0})
    return tmp / "m.safetensors"


def test_parity_dynamic_batch(model_file, tmp_path):
    m = load_model(model_file)
    path = export_onnx(m, tmp_path / "g.onnx")
    sess = onnx_session(path)
    rng = np.random.default_rng(0)
    for b in (1, 10, 80):
        z = rng.standard_normal((b, 12)).astype(np.float32) * 3
        with torch.no_grad():
            ref = m.net(torch.from_numpy(z)).numpy()
        out = run_onnx(sess, z)
        assert out.shape == (b, 30, m.spec.dim)
        assert np.abs(out - ref).max() <= 1e-4


def test_parity_with_output_smoothing(model_file, tmp_path):
    from dataclasses import replace

    m = load_model(model_file)
    G = Generator(replace(m.net.cfg, smooth=0.5))
    G.load_state_dict(m.net.state_dict())
    save_model(tmp_path / "s.safetensors", "dcmm", G, m.spec, {"steps": 0})
    s = load_model(tmp_path / "s.safetensors")
    sess = onnx_session(export_onnx(s, tmp_path / "s.onnx"))
    z = np.random.default_rng(1).standard_normal((5, 12)).astype(np.float32) * 3
    with torch.no_grad():
        ref, plain = s.net(torch.from_numpy(z)).numpy(), m.net(torch.from_numpy(z)).numpy()
    assert np.abs(run_onnx(sess, z) - ref).max() <= 1e-4
    assert np.abs(ref - plain).max() > 1e-3  # the exported graph holds the low-pass


def test_cli(model_file, tmp_path):
    r = subprocess.run([sys.executable, "-m", "dcmm.cli", "export-onnx", "--model", str(model_file),
                        "--out", str(tmp_path / "g.onnx")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "g.onnx").stat().st_size > 1000 and (tmp_path / "g.json").exists()
    assert "Warning" not in r.stderr  # the tracer's notes on the model's fixed sizes are not the user's concern


def test_onnx_backend_search_matches_torch(model_file):
    from dcmm.search import Key, SearchConfig, search_keys
    from dcmm.export import OnnxGenerator
    m = load_model(model_file)
    with torch.no_grad():
        target = m.net(torch.randn(1, 12))[0, 7].numpy()
    cfg = SearchConfig(generations=25, seed=3)
    r_t = search_keys(m.net, m.spec, [Key(pose=target)], cfg)
    r_o = search_keys(OnnxGenerator(m), m.spec, [Key(pose=target)], cfg)
    assert r_o.iterations == r_t.iterations and abs(r_o.error - r_t.error) < 1e-3
    with pytest.raises(ValueError, match="no gradients"):
        search_keys(OnnxGenerator(m), m.spec, [Key(pose=target)], SearchConfig(gradient_steps=2))


def test_cli_onnx_backend_needs_a_gradient_free_method(model_file, tmp_path, capsys):
    from dcmm.cli import main
    from dcmm.generate import write_motion

    m = load_model(model_file)
    with torch.no_grad():
        clip = m.net(torch.randn(1, 12))[0].numpy()
    write_motion(tmp_path / "k.bvh", m.spec, clip)
    args = ["keypose", "--model", str(model_file), "--key", f"{tmp_path / 'k.bvh'}:6", "--backend", "onnx"]
    assert main(args + ["--out", str(tmp_path / "a.bvh")]) == 2  # the default method uses gradients
    assert "--method paper" in capsys.readouterr().err and not (tmp_path / "a.bvh").exists()
    assert main(args + ["--method", "paper", "--max-iter", "5", "--out", str(tmp_path / "b.bvh")]) == 0
    assert "method paper" in capsys.readouterr().out and (tmp_path / "b.bvh").exists()


# ---- an engine's decoder: the JSON next to the graph and nothing of dcmm ----------------------------


def _euler_order(channels: list[str]) -> str:
    return "".join(c[0] for c in channels if c.endswith("rotation"))


def _static_world(sk: dict, values: np.ndarray, joint: int):
    """World rotation and position of ``joint`` posed by one frame of channel values (BVH FK)."""
    from scipy.spatial.transform import Rotation as R

    chain = []
    while joint >= 0:
        chain.append(joint)
        joint = sk["parents"][joint]
    starts = np.cumsum([0] + [len(c) for c in sk["channels"]])
    rot, pos = R.identity(), np.zeros(3)
    for j in reversed(chain):
        ch = sk["channels"][j]
        v = dict(zip(ch, values[starts[j]:starts[j] + len(ch)]))
        local_pos = np.array([v.get(f"{a}position", o) for a, o in zip("XYZ", sk["offsets"][j])])
        order = _euler_order(ch)
        local_rot = R.from_euler(order, [v[f"{a}rotation"] for a in order], degrees=True) if order else R.identity()
        pos = pos + rot.apply(local_pos)
        rot = rot * local_rot
    return rot, pos


def engine_decode(meta: dict, x: np.ndarray):
    """(T, J) local rotations (scipy) and (T, 3) root positions from the ONNX output, reading G.json
    the way an engine would (its "notation" text), with no dcmm code."""
    from scipy.spatial.transform import Rotation as R

    spec, T = meta["spec"], x.shape[0]
    lo, hi = np.asarray(spec["lo"]), np.asarray(spec["hi"])
    raw = np.tile(np.asarray(spec["fill"], float), (T, 1))
    for i, name in enumerate(meta["channels"]):
        raw[:, meta["all_channels"].index(name)] = (x[:, i] + 1) / 2 * (hi[i] - lo[i]) + lo[i]
    ch = lambda name: raw[:, meta["all_channels"].index(name)]  # noqa: E731
    yaw = np.concatenate([[0.0], np.cumsum(ch("root.yaw_rate")[:-1])])
    vx, vz = ch("root.vel_x"), ch("root.vel_z")
    dx, dz = np.cos(yaw) * vx + np.sin(yaw) * vz, -np.sin(yaw) * vx + np.cos(yaw) * vz
    world_pos = np.stack([np.concatenate([[0.0], np.cumsum(dx[:-1])]), ch("root.height"),
                          np.concatenate([[0.0], np.cumsum(dz[:-1])])], axis=1)
    world_rot = R.from_euler("YXZ", np.stack([yaw, ch("root.tilt_x"), ch("root.tilt_z")], 1)) * R.from_quat(spec["root_ref"])
    sk, ref = spec["skeleton"], np.asarray(spec["reference_values"])
    root, parent = spec["root"], spec["skeleton"]["parents"][spec["root"]]
    p_rot, p_pos = _static_world(sk, ref, parent) if parent >= 0 else (R.identity(), np.zeros(3))
    starts = np.cumsum([0] + [len(c) for c in sk["channels"]])
    rots = []
    for j, chans in enumerate(sk["channels"]):
        if j == root:
            rots.append(p_rot.inv() * world_rot)
        elif j in spec["joints"]:
            k = spec["joints"].index(j)
            order = spec["orders"][k]
            rots.append(R.from_euler(order, np.stack([ch(f"{sk['names'][j]}.{a}") for a in order], 1)))
        else:
            order = _euler_order(chans)
            v = dict(zip(chans, ref[starts[j]:starts[j] + len(chans)]))
            one = R.from_euler(order, [v[f"{a}rotation"] for a in order], degrees=True) if order else R.identity()
            rots.append(R.from_quat(np.tile(one.as_quat(), (T, 1))))
    return rots, p_rot.inv().apply(world_pos - p_pos)


def bvh_rotations(path, root: int = 0):
    """(T, J) local rotations and (T, 3) positions of joint ``root`` read from a BVH file's channels with scipy."""
    from scipy.spatial.transform import Rotation as R

    from dcmm.io.bvh import read_bvh

    m = read_bvh(path)
    sk, starts = m.skeleton, np.cumsum([0] + [len(c) for c in m.skeleton.channels])
    rots = []
    for j, chans in enumerate(sk.channels):
        order = _euler_order(chans)
        cols = [starts[j] + list(chans).index(f"{a}rotation") for a in order]
        rots.append(R.from_euler(order, m.values[:, cols], degrees=True))
    root_cols = [starts[root] + list(sk.channels[root]).index(f"{a}position") for a in "XYZ"]
    return rots, m.values[:, root_cols]


@pytest.mark.parametrize("which", ["tiny", "shipped"])
def test_onnx_output_decoded_with_the_json_alone_matches_sample_bvh(model_file, tmp_path, which):
    # The shipped model's root (Hips) has a static parent (joint_Root): its chain is decoded too.
    import json

    from dcmm.cli import main
    from dcmm.modelfile import DEFAULT_MODEL

    model_file = DEFAULT_MODEL if which == "shipped" else model_file

    assert main(["sample", "--model", str(model_file), "--n", "2", "--seed", "4", "--out", str(tmp_path / "s")]) == 0
    assert main(["export-onnx", "--model", str(model_file), "--out", str(tmp_path / "g.onnx")]) == 0
    meta = json.loads((tmp_path / "g.json").read_text())
    z = np.array([json.loads((tmp_path / "s" / f"sample_00{i}.latent.json").read_text())["z"] for i in range(2)])
    out = run_onnx(onnx_session(tmp_path / "g.onnx"), z)
    for i in range(2):
        rots, root = engine_decode(meta, out[i].astype(np.float64))
        want_rots, want_root = bvh_rotations(tmp_path / "s" / f"sample_00{i}.bvh", meta["spec"]["root"])
        assert len(rots) == len(want_rots) and root.shape == want_root.shape == (30, 3)
        worst = max(float(np.degrees((a.inv() * b).magnitude()).max()) for a, b in zip(rots, want_rots))
        assert worst < 0.01, f"clip {i}: a joint differs by {worst:.4f} degrees"
        assert np.abs(root - want_root).max() < 1e-2  # cm (BVH text keeps 6 digits; float32 output)
        assert np.ptp(want_root[:, [0, 2]], axis=0).max() > 0.1  # the root moves: integration is tested


def test_engine_decoder_notices_a_wrong_json(model_file, tmp_path):
    # The planted bugs a review used: channel names rotated by one, lo and hi swapped.
    import json

    m = load_model(model_file)
    export_onnx(m, tmp_path / "g.onnx")
    meta = json.loads((tmp_path / "g.json").read_text())
    x = run_onnx(onnx_session(tmp_path / "g.onnx"), np.ones((1, 12), np.float32))[0].astype(np.float64)
    good, good_root = engine_decode(meta, x)
    rotated = dict(meta, channels=meta["channels"][1:] + meta["channels"][:1])
    swapped = dict(meta, spec=dict(meta["spec"], lo=meta["spec"]["hi"], hi=meta["spec"]["lo"]))
    for bad in (rotated, swapped):
        rots, root = engine_decode(bad, x)
        diff = max(float(np.degrees((a.inv() * b).magnitude()).max()) for a, b in zip(rots, good))
        assert diff > 1.0 or np.abs(root - good_root).max() > 1.0


def test_graph_and_json_declare_the_engine_facing_interface(model_file, tmp_path):
    """What an engine reads before running anything: names, dynamic batch axis, opset, shapes, fps."""
    import json

    import onnx

    from dcmm.export import NOTATION
    m = load_model(model_file)
    path = export_onnx(m, tmp_path / "g.onnx")
    graph = onnx.load(str(path))
    assert [o.version for o in graph.opset_import if o.domain in ("", "ai.onnx")] == [17]

    def dims(v):
        return [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]
    assert [i.name for i in graph.graph.input] == ["z"] and [o.name for o in graph.graph.output] == ["motion"]
    assert dims(graph.graph.input[0]) == ["batch", 12]
    assert dims(graph.graph.output[0]) == ["batch", 30, m.spec.dim]  # the frame axis is no second "batch"
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["inputs"] == {"z": ["batch", 12]}
    assert meta["outputs"] == {"motion": ["batch", 30, m.spec.dim]}
    assert meta["fps"] == m.spec.fps and meta["notation"] == NOTATION
    assert meta["channels"] == m.spec.names and meta["all_channels"] == m.spec.all_names
    assert meta["spec"] == json.loads(json.dumps(m.spec.to_dict()))


def test_onnx_session_threads_and_provider(model_file, tmp_path):
    from dcmm.export import OnnxGenerator
    path = export_onnx(load_model(model_file), tmp_path / "g.onnx")
    for sess, threads in ((onnx_session(path), 1), (onnx_session(path, threads=3), 3),
                          (OnnxGenerator(load_model(model_file), path).session, 1),
                          (OnnxGenerator(load_model(model_file), path, threads=2).session, 2)):
        opts = sess.get_session_options()
        assert (opts.intra_op_num_threads, opts.inter_op_num_threads) == (threads, 1)
        assert sess.get_providers() == ["CPUExecutionProvider"]
