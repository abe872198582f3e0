"""Benchmark provenance: the commit, the command, the data's hash and the machine are recorded."""
import hashlib
import subprocess
import sys

from dcmm.provenance import REPO, provenance, sha256_file


def test_records_commit_data_hash_and_machine(tmp_path):
    data = tmp_path / "d.bin"
    data.write_bytes(b"motion" * 1000)
    p = provenance(seeds={"seed": 7}, data=[data, tmp_path / "missing.bin"], extra_field=1)
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    assert p["commit"] == head and len(head) == 40
    assert p["data"] == {str(data): hashlib.sha256(b"motion" * 1000).hexdigest()}  # a missing file is left out
    assert p["seeds"] == {"seed": 7} and p["extra_field"] == 1
    assert p["command"].split()[0] == "python" or sys.executable.endswith(p["command"].split()[0])
    assert p["machine"]["cpu_capability"] and p["machine"]["torch_threads"] >= 1
    assert all(not f.startswith((" ", "M ")) and f for f in p["dirty"])  # paths, not porcelain codes


def test_sha256_reads_in_chunks(tmp_path):
    f = tmp_path / "big.bin"
    f.write_bytes(bytes(range(256)) * 5000)
    assert sha256_file(f, chunk=1000) == hashlib.sha256(f.read_bytes()).hexdigest()
