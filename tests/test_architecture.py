"""The package's shape: no import cycle among its modules, the library API under the CLI, the sweep without it."""

from __future__ import annotations

import ast
import re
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


def test_no_code_branches_on_a_variant_s_name():
    """Variants are data (configs/variants/): the package names none of them but the default."""
    from rrto_slam.variants import variant_names

    names = [n for n in variant_names() if n != "rrto-graph"]
    for path in PACKAGE.rglob("*.py"):
        text = path.read_text()
        assert not [n for n in names if f'"{n}"' in text or f"'{n}'" in text], path


def test_a_variant_is_a_preset_a_user_can_write(tmp_path):
    from rrto_slam.config import load_config

    own = tmp_path / "no-gate.yaml"
    own.write_text("variant: no-gate\nstages: {gate: false}\n")
    cfg = load_config("fast", ["window.size=4"], variant=str(own))
    assert cfg.variant == "no-gate" and cfg.stages.gate is False and cfg.stages.graph is True
    assert cfg.window.size == 4 and cfg.tracking.pyramid == [4, 2]  # --config and --set lay over the variant
    paper = load_config("default", variant="rrto")
    assert (paper.stages.graph, paper.stages.features, paper.bundle.enabled) == (False, False, False)
    assert load_config("default", ["variant=photometric"]).stages.window is False


def test_every_design_reference_names_a_section_design_md_has():
    import re

    design = (PACKAGE.parent / "docs" / "design.md").read_text()
    sections = {int(m) for m in re.findall(r"^## (\d+)\. ", design, flags=re.M)}
    refs = []
    for path in [*PACKAGE.rglob("*.py"), *(PACKAGE.parent / "configs").rglob("*.yaml")]:
        text = path.read_text()
        assert "DESIGN" not in text, path
        refs += [(path.name, int(n)) for n in re.findall(r"docs/design\.md,?\s+sections?\s+(\d+)", text)]
    assert refs and all(n in sections for _, n in refs), [r for r in refs if r[1] not in sections]


def test_readme_and_docs_are_a_user_s_pages():
    import re

    readme = PACKAGE.parent / "README.md"
    assert readme.stat().st_size <= 16 * 1024
    for path in [readme, *(PACKAGE.parent / "docs").glob("*.md")]:
        text = path.read_text()
        assert "../shared" not in text, path
        assert not re.search(r"(?<![.\w])rounds?\b|\bitem \d+|before item", text), path


def test_the_loop_and_its_classes_stay_small():
    """The loop in pipeline.py, one frame in tracker.py, the paper's back end in backend/rrto.py: none grows into
    the others again."""
    assert len((PACKAGE / "pipeline.py").read_text().splitlines()) <= 500
    for path in PACKAGE.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ClassDef):
                limit = 310 if node.name == "Tracker" else 350  # the sequencer: about 300 lines
                assert node.end_lineno - node.lineno + 1 <= limit, (path.name, node.name)


def test_the_kernel_choice_is_an_argument_not_a_process_wide_switch():
    """No module keeps a switch that one run sets and every later one inherits (tests/test_kernels.py checks that a
    run with ``compiled_kernels: false`` runs no compiled kernel)."""
    for path in PACKAGE.rglob("*.py"):
        text = path.read_text()
        assert not re.search(r"\bset_compiled_kernels\b|\bcompiled_kernels\(\)", text), path


def test_compare_takes_a_variant_preset_file_and_names_its_row_by_it(tmp_path, capsys):
    from rrto_slam.cli import main
    from rrto_slam.synthetic import write_sequence

    write_sequence(tmp_path / "s", frames=4, width=40, height=30, seed=2, video=False)
    own = tmp_path / "presets" / "v.yaml"
    own.parent.mkdir()
    own.write_text("variant: no-gate\nstages: {gate: false, graph: false, features: false}\n")
    out = tmp_path / "cmp"
    assert main(["compare", str(tmp_path / "s"), "--variants", f"photometric,{own}", "--out", str(out), "--config",
                 "fast", "--no-progress", "--set", "local.max_iters=3", "--set", "mapping.replay_iters=1"]) == 0
    assert (out / "no-gate" / "run.json").is_file() and "| no-gate |" in (out / "compare.md").read_text()
    assert sorted(p.name for p in own.parent.iterdir()) == ["v.yaml"]
