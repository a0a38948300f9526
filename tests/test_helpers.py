"""The shared helpers block is byte-identical in every script; datasets/load.py carries the same loader."""
from __future__ import annotations

import ast
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BEGIN = "# ---- shared helpers: identical in every script (tests check) ----"
END = "# ---- end shared helpers ----"
SCRIPTS = sorted((REPO / "algorithms").glob("*.py"))


def helpers_block(path: Path) -> str:
    text = path.read_text()
    assert text.count(BEGIN) == 1 and text.count(END) == 1, f"{path.name}: the helpers block markers must appear once"
    return text[text.index(BEGIN): text.index(END) + len(END)]


def test_every_script_has_the_same_helpers_block():
    reference = helpers_block(REPO / "algorithms" / "bc.py")
    drifted = [p.name for p in SCRIPTS if helpers_block(p) != reference]
    assert not drifted, (f"the shared helpers block differs from bc.py's in {drifted}; copy the block from bc.py "
                         f"(python tools/sync_helpers.py)")


def function_sources(text: str) -> dict[str, str]:
    tree = ast.parse(text)
    return {n.name: ast.get_source_segment(text, n) for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))}


def test_datasets_loader_is_the_helpers_loader():
    block = function_sources(helpers_block(REPO / "algorithms" / "bc.py").split("\n", 1)[1].rsplit("\n", 1)[0])
    loader = function_sources((REPO / "datasets" / "load.py").read_text())
    for name in ("DataError", "load_hdf5", "load_minari", "platform_record"):
        assert loader[name] == block[name], f"datasets/load.py:{name} differs from the scripts' helpers block"


def test_scripts_import_nothing_from_the_repo():
    local = {p.name for p in REPO.iterdir() if p.is_dir() and not p.name.startswith(".")} | {p.stem for p in SCRIPTS}
    for path in SCRIPTS:
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            bad = [n for n in names if n.split(".")[0] in local]
            assert not bad, f"{path.name} imports {bad} from this repository; scripts must be self-contained"


def test_scripts_import_without_side_effects(tmp_path, monkeypatch):
    import importlib.util

    monkeypatch.chdir(tmp_path)
    for path in SCRIPTS:
        spec = importlib.util.spec_from_file_location(f"script_{path.stem}", path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module  # dataclasses look the module up
        spec.loader.exec_module(module)
        assert hasattr(module, "Args") and hasattr(module, "main"), path.name
    assert not list(tmp_path.iterdir()), "importing a script wrote files"


def top_level_definitions(path: Path) -> dict[str, str]:
    """Source of each top-level class, function and constant outside the shared block (but `Args` and `main`,
    which every script has and which differ by design)."""
    text = path.read_text()
    outside = text[:text.index(BEGIN)] + text[text.index(END) + len(END):]
    defs = {}
    for node in ast.parse(outside).body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            name = node.name
        elif isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            name = node.targets[0].id
        else:
            continue
        if name not in ("Args", "main"):
            defs[name] = ast.get_source_segment(outside, node)
    return defs


def test_a_name_defined_in_two_scripts_is_the_same_code():
    """One copy of each shared part: a class, function or constant that two scripts both define outside the
    block is byte-identical in both; parts that differ on purpose carry different names."""
    by_name: dict[str, dict[str, str]] = {}
    for path in SCRIPTS:
        for name, source in top_level_definitions(path).items():
            by_name.setdefault(name, {})[path.name] = source
    drifted = {name: sorted(copies) for name, copies in by_name.items()
               if len(copies) > 1 and len(set(copies.values())) > 1}
    assert not drifted, (f"these names have different code in different scripts: {drifted}; make the copies "
                         f"identical, or rename the one that differs so its name says how")
    assert len([n for n, c in by_name.items() if len(c) > 1]) >= 5, "the check found too few shared parts to be real"


def test_datasets_env_table_is_the_scripts_table():
    """The env table in the shared block is the source; datasets/envs.py must agree with it."""
    namespace: dict = {"__file__": str(REPO / "algorithms" / "bc.py")}
    block = helpers_block(REPO / "algorithms" / "bc.py")
    table = block[block.index("ENVS = {"):block.index("REPO = ")]
    exec(table, namespace)  # the two assignments ENVS and KINDS, nothing else
    sys.path.insert(0, str(REPO))
    from datasets import envs

    assert envs.ENVS == namespace["ENVS"], "datasets/envs.py ENVS differs from the scripts' env table"
    assert tuple(envs.KINDS) == tuple(namespace["KINDS"]), "datasets/envs.py KINDS differs from the scripts' KINDS"
