"""DistributedDataParallel on 2 CPU processes (gloo): generators stay identical, batch is split."""
import json
import os
import socket
import subprocess
import sys

import numpy as np

from tests.tinydata import tiny_dataset


def free_port() -> int:
    """A loopback port nothing listens on now (a fixed port collides with a parallel run)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_cpu_ranks(tmp_path):
    tiny_dataset(tmp_path).save(tmp_path / "ds.safetensors")
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=os.getcwd())
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_addr=127.0.0.1", f"--master_port={free_port()}",
                        "tests/ddp_worker.py", str(tmp_path)], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    ranks = [json.loads((tmp_path / f"rank{i}.json").read_text()) for i in range(2)]
    assert all(x["world"] == 2 and x["step"] == 6 for x in ranks)
    assert ranks[0]["batches"] == ranks[1]["batches"] == [8]  # batch 16 split over 2 ranks
    assert np.array_equal(ranks[0]["g"], ranks[1]["g"])  # identical generators after 6 steps
    assert (tmp_path / "run" / "model.safetensors").exists()
