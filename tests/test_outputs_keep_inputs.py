"""A command never writes over its own inputs (dcmm.io.files.check_outputs), `dcmm serve` leaves the token
file of a server already on its port alone, and `dcmm prepare` takes 0 as a value, not as "unset".

Each refused command must leave every input byte for byte as it was and print one line naming it."""
from __future__ import annotations

import json
import shutil
import socket
from pathlib import Path

import numpy as np
import pytest
import torch

from dcmm.cli import build_parser, commands, main
from dcmm.errors import InputError
from dcmm.export import export_onnx
from dcmm.generate import save_latent
from dcmm.modelfile import load_model, save_model
from dcmm.models import Generator, GeneratorConfig
from tests.tinydata import tiny_dataset


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A tiny dataset, a DCMM model file, two of its latents and a BVH take of its skeleton (never written to)."""
    tmp = tmp_path_factory.mktemp("keep-inputs")
    ds = tiny_dataset(tmp, n=4)
    ds.save(tmp / "d.safetensors")
    torch.manual_seed(0)
    G = Generator(GeneratorConfig(latent_dim=12, pose_dim=ds.spec.dim, widths=(32, 32, 16, 16, 16)))
    save_model(tmp / "m.safetensors", "dcmm", G, ds.spec, {"steps": 0})
    m = load_model(tmp / "m.safetensors")
    for name, seed in (("a", 0), ("b", 1)):
        save_latent(tmp / f"{name}.latent.json", np.random.default_rng(seed).normal(size=12), model=m)
    return {"data": tmp / "d.safetensors", "model": tmp / "m.safetensors", "a": tmp / "a.latent.json", "b": tmp / "b.latent.json",
            "bvh": sorted((tmp / "bvh").glob("*.bvh"))[0]}


@pytest.fixture
def work(tiny, tmp_path, monkeypatch):
    """The inputs copied into a folder of the test's own, which is the working directory."""
    for name in ("a", "b", "bvh"):
        shutil.copy(tiny[name], tmp_path / tiny[name].name)
    monkeypatch.chdir(tmp_path)
    return {"data": str(tiny["data"]), "model": str(tiny["model"]), "a": tiny["a"].name, "b": tiny["b"].name, "bvh": tiny["bvh"].name}


def refused(argv: list[str], capsys, *kept: str) -> str:
    """Run ``dcmm argv``; it must exit 2 with one error line and leave the files ``kept`` as they were."""
    before = {p: Path(p).read_bytes() for p in kept}
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and ("would overwrite" in err or "same file" in err), err
    assert "choose another --out" in err, err
    for p, data in before.items():
        assert Path(p).read_bytes() == data, f"{p} was overwritten"
    return err


# ---- the shared check ---------------------------------------------------------------------------


def test_check_outputs_sees_one_file_through_any_spelling(tmp_path, monkeypatch):
    from dcmm.io.files import check_outputs

    (tmp_path / "s").mkdir()
    a = tmp_path / "s" / "a.bvh"
    a.write_text("input")
    (tmp_path / "alias").symlink_to(tmp_path / "s")
    (tmp_path / "link.bvh").symlink_to(a)
    monkeypatch.chdir(tmp_path)
    for spelling in ("s/a.bvh", "./s/../s/a.bvh", "alias/a.bvh", "link.bvh", str(a)):
        with pytest.raises(InputError, match=r"--out \(.*\) would overwrite latent A \(s/a\.bvh\)"):
            check_outputs({"--out": spelling}, {"latent A": "s/a.bvh"})
    check_outputs({"--out": "s/b.bvh", "its latent": "alias/b.latent.json"}, {"latent A": a, "not given": None})


def test_check_outputs_refuses_two_outputs_on_one_file(tmp_path):
    from dcmm.io.files import check_outputs

    with pytest.raises(InputError, match=r"--out and its spec are the same file"):
        check_outputs({"--out": tmp_path / "g.json", "its spec": tmp_path / "x" / ".." / "g.json"}, {})


# ---- every command with --out ---------------------------------------------------------------------


@pytest.mark.parametrize("out", ["{a}", "./{a}"])
def test_interpolate_out_on_latent_a(work, capsys, out):
    err = refused(["interpolate", work["a"], work["b"], "--t", "0.5", "--model", work["model"],
                   "--out", out.format(**work)], capsys, work["a"], work["b"])
    assert "latent A" in err and work["a"] in err


def test_interpolate_latent_next_to_out_on_latent_a(work, capsys, tmp_path):
    (tmp_path / "alias").symlink_to(tmp_path)
    for out in ("a.bvh", "alias/a.bvh"):  # writes a.latent.json next to the BVH: latent A itself
        err = refused(["interpolate", work["a"], work["b"], "--t", "0.5", "--model", work["model"], "--out", out],
                      capsys, work["a"])
        assert "the latent file written next to --out" in err and "latent A" in err
    assert not (tmp_path / "a.bvh").exists()


def test_transition_out_on_latent_b(work, capsys):
    err = refused(["transition", work["a"], work["b"], "--via", "paper", "--model", work["model"], "--out", work["b"]],
                  capsys, work["b"])
    assert "latent B" in err


def test_keypose_out_on_its_key_clip(work, capsys):
    err = refused(["keypose", "--key", f"{work['bvh']}:10", "--model", work["model"], "--method", "paper",
                   "--max-iter", "2", "--out", work["bvh"]], capsys, work["bvh"])
    assert f"--key {work['bvh']}:10" in err


def test_view_and_mirror_out_on_their_bvh(work, capsys):
    refused(["view", work["bvh"], "--out", work["bvh"]], capsys, work["bvh"])
    refused(["mirror", work["bvh"], "--out", work["bvh"]], capsys, work["bvh"])


def test_prepare_out_on_its_source(work, capsys):
    refused(["prepare", work["bvh"], "--out", work["bvh"], "--quiet", "--workers", "1"], capsys, work["bvh"])


def test_compose_out_on_its_timeline_or_a_segment_latent(work, capsys, tmp_path):
    (tmp_path / "t").mkdir()
    timeline = tmp_path / "t" / "timeline.json"
    timeline.write_text(json.dumps({"mode": "transitions", "via": "paper",
                                    "segments": [{"latent": "../a.latent.json"}, {"latent": "../b.latent.json"}]}))
    for out, what in ((timeline, "the timeline"), (tmp_path / work["b"], "segment 1's latent")):
        err = refused(["compose", str(timeline), "--model", work["model"], "--out", str(out)], capsys,
                      str(timeline), work["b"])
        assert what in err


def test_export_onnx_out_named_json(work, capsys, tmp_path):
    """The decoding spec goes to OUT with suffix .json: an OUT named .json would be one file for both."""
    refused(["export-onnx", "--model", work["model"], "--out", "g.json"], capsys)
    assert not (tmp_path / "g.json").exists()
    with pytest.raises(InputError, match="same file"):
        export_onnx(load_model(work["model"]), tmp_path / "g.json")


def test_train_init_from_in_its_own_run_folder(work, capsys, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(work["model"], run / "model.safetensors")
    err = refused(["train", "--data", work["data"], "--out", str(run), "--init-from",
                   str(run / "model.safetensors"), "--dry-run"], capsys, str(run / "model.safetensors"))
    assert "--init-from" in err


def test_sample_into_the_folder_of_a_model_keeps_it(work, tmp_path):
    """Sampling next to the model (its run folder) is no clash: only the names sample writes are."""
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(work["model"], run / "model.safetensors")
    assert main(["sample", "--model", str(run / "model.safetensors"), "--n", "1", "--out", str(run)]) == 0
    assert (run / "model.safetensors").read_bytes() == Path(work["model"]).read_bytes()


# ---- dcmm serve: the token file -------------------------------------------------------------------


def test_serve_on_a_port_in_use_leaves_the_running_servers_token_file(work, capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "cfg"))
    with socket.create_server(("127.0.0.1", 0)) as running:  # the server already on the port
        port = running.getsockname()[1]
        token = tmp_path / "cfg" / "dcmm" / f"server-{port}.json"
        token.parent.mkdir(parents=True)
        token.write_text('{"url": "http://127.0.0.1/", "header": "X-DCMM-Token", "token": "theirs"}')
        assert main(["serve", "--port", str(port), "--model", work["model"]]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and f"port {port}" in err and "already in use" in err, err
        assert json.loads(token.read_text())["token"] == "theirs"


def test_serve_writes_its_token_file_once_listening_and_removes_only_its_own(work, tmp_path, monkeypatch):
    import uvicorn

    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "cfg"))
    seen = {}

    def run(server, sockets=None):  # instead of serving: what the server was given, then stop at once
        port = sockets[0].getsockname()[1]
        path = tmp_path / "cfg" / "dcmm" / f"server-{port}.json"
        seen.update(port=port, path=path, token=json.loads(path.read_text())["token"])
        with pytest.raises(OSError):  # the port is held: a second server could not have written the file
            socket.create_server(("127.0.0.1", port))
        if seen.get("replace"):  # another process took the file over meanwhile: it stays
            path.write_text('{"token": "theirs"}')

    monkeypatch.setattr(uvicorn.Server, "run", run)
    assert main(["serve", "--port", "0", "--model", work["model"]]) == 0
    assert seen["token"] and not seen["path"].exists()
    seen["replace"] = True
    assert main(["serve", "--port", "0", "--model", work["model"]]) == 0
    assert json.loads(seen["path"].read_text())["token"] == "theirs"


# ---- dcmm prepare: 0 is a value -------------------------------------------------------------------


def test_prepare_takes_a_given_zero_as_given(monkeypatch):
    """A window or stride of 0 that got past the parser reaches the data as 0 (to be refused there), never
    replaced by the default; a flag left out is the default."""
    seen = []

    def prepare(sources, cfg, **kw):  # instead of reading the sources: the settings prepare was given
        seen.append(cfg)
        raise InputError("stop here")

    monkeypatch.setattr(commands, "prepare", prepare)
    for window, stride in ((None, None), (0, 0)):
        a = build_parser().parse_args(["prepare", "x.bvh", "--out", "d.safetensors"])
        a.window, a.stride = window, stride
        with pytest.raises(InputError, match="stop here"):
            commands.cmd_prepare(a)
    assert [(c.window, c.stride, c.dense_below == 0) for c in seen] == [(30, 10, False), (0, 0, True)]


@pytest.mark.parametrize("flag", ["--window", "--stride"])
def test_prepare_zero_window_or_stride_writes_nothing(work, tmp_path, flag):
    with pytest.raises(SystemExit) as e:
        main(["prepare", work["bvh"], "--out", "d.safetensors", flag, "0", "--quiet", "--workers", "1"])
    assert e.value.code == 2 and not (tmp_path / "d.safetensors").exists()


def test_servers_on_one_port_at_two_addresses_keep_a_token_file_each(work, tmp_path, monkeypatch):
    """127.0.0.1 and ::1 can both listen on one port: each server writes (and at exit removes) its own file,
    under the name the Blender add-on reads for that URL."""
    import importlib.util

    import uvicorn

    from dcmm.server.sessions import token_file

    client = Path(__file__).parents[1] / "dcmm" / "blender" / "dcmm_blender" / "client.py"
    spec = importlib.util.spec_from_file_location("addon_client", client)  # without bpy: the add-on's client alone
    addon = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(addon)
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "cfg"))

    def first(url: str, written: list[Path]) -> Path:  # the file the add-on reads for url, given those written
        return next(p for p in addon.token_files(url) if p in written)

    for address, url in (("127.0.0.1", "http://127.0.0.1:8000/"), ("127.0.0.1", "http://localhost:8000"),
                         ("0.0.0.0", "http://127.0.0.1:8000/"), ("0.0.0.0", "http://studio.lan:8000/"),
                         ("::", "http://[::1]:8000/"), ("::1", "http://[::1]:8000/"), ("::1", "http://localhost:8000"),
                         ("::1", "http://[0:0:0:0:0:0:0:1]:8000"), ("192.168.1.5", "http://192.168.1.5:8000/"),
                         ("fe80::1%eth0", "http://[fe80::1%25eth0]:8000/")):
        assert first(url, [token_file(address, 8000)]) == token_file(address, 8000), (address, url)
    # two servers on one port: each URL finds its own server's file first
    both = [token_file("127.0.0.1", 8000), token_file("::1", 8000)]
    assert first("http://[::1]:8000", both) == both[1] and first("http://127.0.0.1:8000", both) == both[0]
    assert token_file("127.0.0.1", 8000).name == "server-8000.json"  # the name README and scripts use
    assert token_file("::1", 8000).name == "server-__1-8000.json"
    with pytest.raises(ValueError):  # a name, not a number, never reaches a file name
        token_file("../../escaped", 8000)
    for bad in ("http://127.0.0.1:99999/", "127.0.0.1:8000", "localhost:8000"):  # no scheme: "server-80.json" was named
        with pytest.raises(addon.ServerError, match="not a server URL: write http://HOST:PORT"):
            addon.token_files(bad)
    if not socket.has_ipv6:
        pytest.skip("no IPv6 on this machine: the second address cannot be bound")
    with socket.create_server(("127.0.0.1", 0)) as running:
        port = running.getsockname()[1]
        try:
            socket.create_server(("::1", port), family=socket.AF_INET6).close()
        except OSError:
            pytest.skip("::1 cannot be bound beside 127.0.0.1 on this machine")
        theirs = token_file("127.0.0.1", port)
        theirs.parent.mkdir(parents=True)
        theirs.write_text('{"token": "theirs"}')  # the server on 127.0.0.1
        seen = {}

        def run(server, sockets=None):
            seen["token"] = json.loads(token_file("::1", port).read_text())["token"]

        monkeypatch.setattr(uvicorn.Server, "run", run)
        assert main(["serve", "--host", "::1", "--port", str(port), "--model", work["model"]]) == 0
    assert seen["token"] != "theirs" and json.loads(theirs.read_text())["token"] == "theirs"
    assert not token_file("::1", port).exists()


def test_serve_stopped_by_sigterm_removes_its_token_file(work, tmp_path):
    """kill (or a service manager) stops `dcmm serve` with SIGTERM, which uvicorn raises again once it has
    shut down: the command still ends through its clean-up, as on Ctrl-C, and exits 0."""
    import os
    import signal
    import subprocess
    import sys

    from tests.test_blender_addon import wait_ready

    env = dict(os.environ, XDG_CONFIG_HOME=str(tmp_path / "cfg"), OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-u", "-m", "dcmm.cli", "serve", "--port", "0", "--model", work["model"]],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=Path(__file__).parents[1])
    try:
        lines = []
        for line in proc.stdout:  # blocks until the server prints its URL and token file (no sleeps)
            lines.append(line)
            if line.startswith("token for scripts"):
                break
        url = next(x for x in lines if x.startswith("DCMM editor: ")).split()[2].split("#")[0].rstrip("/")
        path = Path(lines[-1].split("(also in ")[1].split(",")[0])
        assert path.exists() and path.parent.parent == tmp_path / "cfg"
        wait_ready(url, proc)  # serving: uvicorn's signal handlers are in place
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 0, proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not path.exists()


def test_an_output_that_is_a_folder_is_refused_before_anything_is_written(work, capsys, tmp_path):
    """``x.latent.json`` a folder: the command stops before writing ``x.bvh`` (it replaced it, then failed)."""
    (tmp_path / "x.latent.json").mkdir()
    (tmp_path / "x.bvh").write_text("OLD")
    assert main(["interpolate", work["a"], work["b"], "--t", "0.5", "--model", work["model"], "--out", "x.bvh"]) == 2
    err = capsys.readouterr().err
    assert "the latent file written next to --out (x.latent.json) is a folder" in err, err
    assert (tmp_path / "x.bvh").read_text() == "OLD"


def test_outputs_not_named_bvh_keep_latents_of_their_own(work, capsys, tmp_path):
    """``--out take.v1`` and ``--out take.v2`` wrote one ``take.latent.json``; now each its own."""
    from dcmm.cli.commands import _latent_path

    assert _latent_path("out/take.BVH") == Path("out/take.latent.json")
    assert _latent_path("out/take.v1") == Path("out/take.v1.latent.json")
    for t, out in (("0.25", "take.v1"), ("0.75", "take.v2")):
        assert main(["interpolate", work["a"], work["b"], "--t", t, "--model", work["model"], "--out", out]) == 0
    a, b = (json.loads((tmp_path / f"take.v{k}.latent.json").read_text())["z"] for k in (1, 2))
    assert a != b and not (tmp_path / "take.latent.json").exists()
