"""Mutation testing of the core modules with mutmut, one group at a time, and the score of each.

A group is a module (or a few functions of one) and the test files that are *its* tests: each group
runs in its own folder under ``build/mutation/<group>`` (links to ``dcmm`` and ``tests`` and a
generated ``pyproject.toml``), so that a mutant of ``io/bvh.py`` is judged by ``tests/test_bvh.py``
alone and not by whatever other test happens to parse a file. mutmut runs, for each mutant, only
the tests of the group that reach the mutated function.

Score per group = killed / (total - equivalent - message strings), where
- *killed* counts mutants a test failed on or that timed out (a hang is caught);
- *equivalent* are listed with the reason in ``scripts/mutation_equivalent.txt``;
- *message strings* are found here: mutants whose only change is a string inside a ``raise``, a
  warning or a print (the wording of an error is not behaviour a test should pin letter by letter).
A mutant no test reaches counts as surviving.

    python scripts/mutation.py                 # every group (``make mutation``)
    python scripts/mutation.py kinematics bvh  # some groups
    python scripts/mutation.py --report        # scores of what has run, without running
"""
from __future__ import annotations

import argparse
import ast
import functools
import json
import os
import shutil
import subprocess
import sys
import tomllib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
WORK = ROOT / "build" / "mutation"
EQUIVALENT_FILE = ROOT / "scripts" / "mutation_equivalent.txt"
KILLED_CODES = {1, 3, -24, 24, 36, 152, 255, -11, -9}  # mutmut's killed, timeout and crash codes
# calls whose string arguments are only words of a message (warnings, prints, errors)
MESSAGE_CALLS = {"warn", "print", "HTTPException", "info", "warning", "error", "debug"}


@dataclass
class Group:
    name: str            # folder name and the name on the command line
    module: str          # source file mutated, relative to the repository
    tests: list[str]     # its tests: files or pytest node ids
    mutants: list[str]   # mutmut name globs of the functions under test ("dcmm.paths.x_slerp*")
    note: str = ""       # what the group covers, for the report
    message_calls: tuple[str, ...] = ()  # calls whose arguments only word an error message
    select: str = ""     # pytest -k expression leaving out tests too slow to run once per mutant


GROUPS = [
    Group("kinematics", "dcmm/kinematics.py", ["tests/test_kinematics.py"], ["dcmm.kinematics.*"]),
    # test_bvh_fuzz.py draws hundreds of examples per test: too slow to run once per mutant
    # the tokenizer's next(what) / number(what): ``what`` is only the error's "expected ..." wording
    Group("bvh", "dcmm/io/bvh.py", ["tests/test_bvh.py"], ["dcmm.io.bvh.*"], message_calls=("next", "number")),
    Group("bvhwrite", "dcmm/io/bvhwrite.py", ["tests/test_bvh.py"], ["dcmm.io.bvhwrite.*"],
          note="the BVH writer and root_positions_only"),
    Group("export", "dcmm/export.py", ["tests/test_export.py"], ["dcmm.export.*"]),
    # the real-data cases read and fit 40 clips per test: minutes per mutant; the synthetic ones stay
    Group("features", "dcmm/features.py", ["tests/test_features.py"], ["dcmm.features.*"], select="not real"),
    # test_cli_end_to_end runs the CLI in subprocesses (half a minute): the other edit tests stay
    Group("objective", "dcmm/search/objective.py", ["tests/test_edit.py"],
          ["dcmm.search.objective.xǁKeyObjectiveǁ*", "dcmm.search.objective.x_ordered_landing__*"],
          note="the key objective and the ordering of keys", select="not cli_end_to_end"),
    Group("keys", "dcmm/search/keys.py", ["tests/test_keys_from_files.py"], ["dcmm.search.keys.x_key_from_motion__*"],
          note="key_from_motion"),
    Group("paths", "dcmm/paths.py", ["tests/test_edit.py"],
          ["dcmm.paths.x_slerp__*", "dcmm.paths.x__orthogonal__*", "dcmm.paths.x_lerp_details__*",
           "dcmm.paths.x_transition__*", "dcmm.paths.x_interpolate__*"],
          note="slerp, interpolate, the paper's transition", select="not cli_end_to_end"),
    # atomic writes, the outputs-spare-inputs check and the bounded JSON read (the serve subprocess test left out)
    Group("files", "dcmm/io/files.py",
          ["tests/test_outputs_keep_inputs.py", "tests/test_bvh.py", "tests/test_input_bounds.py"],
          [f"dcmm.io.files.x_{f}__*" for f in ("atomic_path", "atomic_write_text", "atomic_write_bytes",
                                                "read_small_text", "_file_key", "check_outputs")],
          note="atomic_path, read_small_text, check_outputs",
          select="not sigterm and (keep or atomic or rename or midway or read_errors or read_only_up_to or small_text or outputs "
                 "or overwrite or same_file or errno or write_what)"),
    Group("sandbox", "dcmm/server/dataroot.py",
          [f"tests/test_server.py::{t}" for t in (
              "test_data_list_folder", "test_data_open", "test_data_open_malformed_422",
              "test_data_open_missing_404", "test_path_traversal_rejected", "test_data_zip_root",
              "test_no_data_root_404", "test_data_open_validation",
              "test_data_root_lists_only_safe_bvh_members_of_every_archive",
              "test_data_root_listing_is_cached_for_30_seconds", "test_data_root_path_that_cannot_be_resolved_is_outside",
              "test_data_root_refusals_name_the_path_and_the_reason",
              "test_data_root_reads_a_clip_of_exactly_the_size_limit_and_archive_members",
              "test_a_zip_data_root_names_its_members_directly")],
          ["dcmm.server.dataroot.xǁDataRootǁ*", "dcmm.server.dataroot.x__check_rel__*",
           "dcmm.server.dataroot.x__safe_rel__*"],
          note="class DataRoot and its path checks"),
]


def prepare(group: Group) -> Path:
    """The group's folder: links to the code and tests and a pyproject.toml of its own."""
    d = WORK / group.name
    d.mkdir(parents=True, exist_ok=True)
    for name in ("dcmm", "tests"):
        link = d / name
        if not link.exists():
            link.symlink_to(ROOT / name)
    select = ["-k", group.select] if group.select else []
    pytest_ini = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]
    lines = ["[tool.mutmut]", 'source_paths = ["dcmm"]', f"only_mutate = {json.dumps([group.module])}",
             f"pytest_add_cli_args_test_selection = {json.dumps(group.tests + select)}",
             "", "[tool.pytest.ini_options]"]
    lines += [f"{k} = {json.dumps(v)}" for k, v in pytest_ini.items() if k != "testpaths"]
    text = "\n".join(lines) + "\n"
    if not (d / "pyproject.toml").exists() or (d / "pyproject.toml").read_text() != text:
        (d / "pyproject.toml").write_text(text)
    return d


def run(group: Group) -> int:
    d = prepare(group)
    # mutmut copies the tests once and never refreshes the copy: start from a fresh one
    shutil.rmtree(d / "mutants", ignore_errors=True)
    env = dict(os.environ)
    # the real data is found next to the repository, not next to the mutants' copy of the tests
    env.setdefault("DCMM_DATA", str(ROOT.parent / "shared" / "data"))
    mutmut = Path(sys.executable).with_name("mutmut")
    cmd = [str(mutmut), "run", "--max-children", "1", *group.mutants]
    print(f"== {group.name}: {' '.join(cmd)}  (in {d}, log in mutmut.log)", flush=True)
    with open(d / "mutmut.log", "w") as log:
        return subprocess.call(cmd, cwd=d, env=env, stdout=log, stderr=subprocess.STDOUT)


def load_equivalent() -> dict[str, str]:
    """``mutant name -> reason`` from the equivalents file (``name  # reason`` lines)."""
    out = {}
    for line in EQUIVALENT_FILE.read_text().splitlines():
        name, _, reason = line.partition("#")
        if name.strip():
            if not reason.strip():
                raise SystemExit(f"{EQUIVALENT_FILE}: {name.strip()} has no reason; write one after '#'")
            out[name.strip()] = reason.strip()
    return out


class _MaskMessages(ast.NodeTransformer):
    """Blanks every string (or None put in its place) inside raise statements, message calls and docstrings."""

    def __init__(self, calls: set[str], wording_calls: set[str]):
        self.calls = calls                  # their string arguments are message text
        self.wording_calls = wording_calls  # every argument is message text (the tokenizer's ``what``)
        self.depth = 0

    def _masked(self, node):
        self.depth += 1
        self.generic_visit(node)
        self.depth -= 1
        return node

    def visit_Raise(self, node):
        return self._masked(node)

    def visit_Call(self, node):
        f = node.func
        name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", "")
        if name in self.wording_calls:
            node.args = [ast.Constant("") for _ in node.args]
            return self.generic_visit(node)
        return self._masked(node) if name in self.calls else self.generic_visit(node)

    def visit_Expr(self, node):  # a docstring or a bare string statement
        if isinstance(node.value, ast.Constant) and isinstance(node.value.value, str):
            return ast.Expr(ast.Constant(""))
        return self.generic_visit(node)

    def visit_Constant(self, node):
        return ast.Constant("") if self.depth and (node.value is None or isinstance(node.value, str)) else node

    def visit_JoinedStr(self, node):
        return ast.Constant("") if self.depth else self.generic_visit(node)


def function_bodies(path: Path, calls: set[str], wording_calls: set[str]) -> dict[str, tuple[str, Counter]]:
    """Name -> (masked AST dump, the values interpolated into f-strings) of every function in
    mutmut's copy of a module."""
    out = {}
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            values = Counter(ast.dump(v.value) for v in ast.walk(node) if isinstance(v, ast.FormattedValue))
            masked = _MaskMessages(calls, wording_calls).visit(ast.parse(ast.unparse(node)))
            body = masked.body[0]
            body.name = ""
            out[node.name] = (ast.dump(body), values)
    return out


@functools.lru_cache(maxsize=8)
def _function_sources(mutated: Path) -> dict[str, str]:
    return {n.name: ast.unparse(n) for n in ast.walk(ast.parse(mutated.read_text()))
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))}


def changed_line(mutated: Path, name: str, context: int = 25) -> str:
    """``...old...  ->  ...new...``: the text a mutant changes, with a little context."""
    funcs = _function_sources(mutated)
    short = name.rsplit(".", 1)[1]
    orig_name = short.rsplit("__mutmut_", 1)[0] + "__mutmut_orig"
    old, new = funcs.get(orig_name, ""), funcs.get(short, "").replace(short, orig_name, 1)
    a = 0
    while a < min(len(old), len(new)) and old[a] == new[a]:
        a += 1
    b = 0
    while b < min(len(old), len(new)) - a and old[-1 - b] == new[-1 - b]:
        b += 1
    lo = max(0, a - context)
    cut = lambda t: " ".join(t[lo:len(t) - b + context].split())  # noqa: E731
    return f"{cut(old)}  ->  {cut(new)}"


def message_string_mutants(mutated: Path, names: list[str], wording_calls: set[str]) -> set[str]:
    bodies = function_bodies(mutated, MESSAGE_CALLS, wording_calls)
    out = set()
    for full in names:
        short = full.rsplit(".", 1)[1]
        orig = short.rsplit("__mutmut_", 1)[0] + "__mutmut_orig"
        # only the words changed, and no value a message shows (a frame number, a name) was altered
        if short in bodies and orig in bodies and bodies[short][0] == bodies[orig][0] \
                and not bodies[short][1] - bodies[orig][1]:
            out.add(full)
    return out


@dataclass
class Score:
    group: str
    total: int = 0
    killed: int = 0
    equivalent: list[str] = field(default_factory=list)
    messages: list[str] = field(default_factory=list)
    surviving: list[str] = field(default_factory=list)
    not_run: int = 0

    @property
    def counted(self) -> int:
        return self.total - len(self.equivalent) - len(self.messages)

    def line(self) -> str:
        pct = 100.0 * self.killed / self.counted if self.counted else float("nan")  # not-run ones count as survivors
        extra = f", {self.not_run} not run yet" if self.not_run else ""
        return (f"{self.group:11s} {self.killed:4d} / {self.counted:4d} killed = {pct:5.1f} %  "
                f"({self.total} mutants, {len(self.equivalent)} equivalent, {len(self.messages)} message "
                f"strings, {len(self.surviving)} surviving{extra})")


def score(group: Group, equivalent: dict[str, str]) -> Score | None:
    import fnmatch
    meta = WORK / group.name / "mutants" / (group.module + ".meta")
    if not meta.exists():
        return None
    codes = json.loads(meta.read_text())["exit_code_by_key"]
    names = sorted(k for k in codes if any(fnmatch.fnmatch(k, g) for g in group.mutants))
    messages = message_string_mutants(WORK / group.name / "mutants" / group.module, names, set(group.message_calls))
    s = Score(group.name, total=len(names))
    for n in names:
        code = codes[n]
        if n in messages:
            s.messages.append(n)
        elif n in equivalent:
            s.equivalent.append(n)
        elif code is None:  # not run yet: counted as surviving until it is
            s.not_run += 1
        elif code in KILLED_CODES:
            s.killed += 1
        else:
            s.surviving.append(n)
    return s


def main(argv=None) -> int:
    names = [g.name for g in GROUPS]
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("groups", nargs="*", help=f"groups to run (default: all of {names})")
    ap.add_argument("--report", action="store_true", help="only print the scores of what has run")
    ap.add_argument("--json", type=Path, help="also write the scores and surviving mutants here")
    args = ap.parse_args(argv)
    unknown = sorted(set(args.groups) - set(names))
    if unknown:
        ap.error(f"unknown group(s) {unknown}; choose from {names}")
    by_name = {g.name: g for g in GROUPS}
    chosen = [by_name[n] for n in args.groups] if args.groups else GROUPS  # in the order given
    if not args.report:
        for g in chosen:
            run(g)
    equivalent = load_equivalent()
    out = {}
    for g in chosen:
        s = score(g, equivalent)
        if s is None:
            print(f"{g.name:11s} not run")
            continue
        print(s.line())
        mutated = WORK / g.name / "mutants" / g.module
        for n in s.surviving:
            print(f"    surviving: {n}: {changed_line(mutated, n)}")
        out[g.name] = {"module": g.module, "tests": g.tests, "mutants": g.mutants, "total": s.total,
                       "killed": s.killed, "counted": s.counted, "equivalent": s.equivalent,
                       "message_strings": len(s.messages), "surviving": s.surviving, "not_run": s.not_run}
    if args.json:
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
