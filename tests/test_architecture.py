"""The package's shape: no import cycle among its modules, the library API under the CLI, the sweep without it."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "rrto_slam"


def _modules() -> dict[str, Path]:
    out = {}
    for f in PACKAGE.rglob("*.py"):
        parts = f.relative_to(PACKAGE.parent).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return out


def import_graph() -> dict[str, set[str]]:
    """Module -> the project modules it imports, at module level or inside a function. ``from rrto_slam import
    NAME`` is an edge to ``rrto_slam.NAME`` where that is a module; a name defined in the package's ``__init__``
    is no edge (Python loads the package before any of its modules, so it cannot close a cycle)."""
    mods = _modules()
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for mod, path in mods.items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "rrto_slam":
                for alias in node.names:
                    sub = f"{node.module}.{alias.name}"
                    if sub in mods:
                        graph[mod].add(sub)
                    elif node.module != "rrto_slam":
                        graph[mod].add(node.module)
            elif isinstance(node, ast.Import):
                graph[mod] |= {a.name for a in node.names if a.name in mods and a.name != "rrto_slam"}
        graph[mod].discard(mod)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycle_among_the_modules():
    graph = import_graph()
    assert "rrto_slam.cli" in graph and "rrto_slam.api" in graph["rrto_slam.cli"]
    assert cycles(graph) == []


def test_the_cycle_check_sees_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_module_imports_the_cli_and_the_sweep_parses_no_argv():
    graph = import_graph()
    assert [m for m, deps in graph.items() if "rrto_slam.cli" in deps] == []
    assert "argparse" not in (PACKAGE / "sweep.py").read_text()


def test_the_library_api_is_the_package_s():
    import rrto_slam
    from rrto_slam import api

    assert rrto_slam.track is api.track and rrto_slam.make_config is api.make_config


def test_track_from_a_notebook_gives_the_trajectory_the_cli_writes(tmp_path):
    from rrto_slam import track
    from rrto_slam.cli import main
    from rrto_slam.file_interface import read_tum_trajectory
    from rrto_slam.synthetic import write_sequence

    write_sequence(tmp_path / "s", frames=4, width=40, height=30, seed=2, video=False)
    fast = ["local.max_iters=3", "mapping.replay_iters=1"]
    result = track(tmp_path / "s", tmp_path / "a", config="fast", overrides=fast, progress=False, max_frames=3)
    assert result.summary["status"] == "complete" and result.poses_c2w.shape == (3, 4, 4)
    assert main(["track", str(tmp_path / "s"), "--out", str(tmp_path / "b"), "--config", "fast", "--no-progress",
                 "--max-frames", "3", *[a for kv in fast for a in ("--set", kv)]]) == 0
    ts, poses = read_tum_trajectory(tmp_path / "b" / "trajectory.txt")
    assert (tmp_path / "a" / "trajectory.txt").read_bytes() == (tmp_path / "b" / "trajectory.txt").read_bytes()
    assert abs(poses - result.poses_c2w).max() < 1e-9
