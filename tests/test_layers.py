"""The package's layers: imports run one way only (no module imports a higher layer), and the deployment imports
no JAX. Every import statement counts, those inside functions too."""

import ast
import pathlib

import pytest

PACKAGE = pathlib.Path(__file__).resolve().parent.parent / "fallmace"

# Lowest first. A module may import its own layer and the layers below it.
LAYERS = {
    "fallmace.paper": 0, "fallmace.config": 0, "fallmace.infra": 0,
    "fallmace.model": 1, "fallmace.sim": 1,
    "fallmace.planning": 2,
    "fallmace.learning": 3,
    "fallmace.body": 4,
    "fallmace.experiment": 5, "fallmace.rl": 5, "fallmace.reflex": 5,
    "fallmace.evaluation": 6,
    "fallmace.apps": 7, "fallmace.__main__": 7,
}
DEPLOY_MAY_IMPORT = ("fallmace.deploy", "fallmace.infra.export_format", "fallmace.infra.state_domain")
NOT_IN_DEPLOY = ("jax", "flax", "optax", "mujoco", "brax")
NOT_IN_SIM = ("jax", "flax", "optax", "brax")
"""The CPU deployment loop (``fallmace.sim``) runs the numpy policies in CPU MuJoCo: no JAX either."""


def layer_of(module: str) -> int | None:
    for prefix, rank in LAYERS.items():
        if module == prefix or module.startswith(prefix + "."):
            return rank
    return None


def modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        if "robots" in path.relative_to(PACKAGE).parts:
            continue  # robot folders are data (their generator scripts are not part of the library)
        rel = path.relative_to(PACKAGE.parent).with_suffix("")
        name = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
        yield name, path


def imports(path: pathlib.Path) -> list[str]:
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append(node.module)
            if node.module == "fallmace":  # from fallmace import paper
                out += [f"fallmace.{a.name}" for a in node.names]
    return out


def test_every_module_has_a_layer():
    unplaced = [name for name, _ in modules() if name not in ("fallmace",) and layer_of(name) is None
                and not name.startswith("fallmace.deploy")]
    assert not unplaced, f"modules outside every layer (add them to LAYERS): {unplaced}"


@pytest.mark.parametrize("name,path", list(modules()), ids=lambda x: str(x) if isinstance(x, str) else "")
def test_imports_run_downward(name, path):
    if name.startswith("fallmace.deploy"):
        bad = [m for m in imports(path) if (m.startswith("fallmace") and not m.startswith(DEPLOY_MAY_IMPORT))
               or m.split(".")[0] in NOT_IN_DEPLOY]
        assert not bad, f"{name} (the numpy deployment) imports {bad}"
        return
    if name.startswith("fallmace.sim"):
        bad = [m for m in imports(path) if m.split(".")[0] in NOT_IN_SIM]
        assert not bad, f"{name} (the CPU deployment loop) imports {bad}"
    own = layer_of(name)
    if own is None:
        return
    upward = [(m, layer_of(m)) for m in imports(path) if m.startswith("fallmace.") and (layer_of(m) or 0) > own]
    assert not upward, f"{name} (layer {own}) imports higher layers: {upward}"


def test_the_checker_sees_an_upward_import(tmp_path):
    """The walk finds imports inside functions, so the direction test can fail."""
    f = tmp_path / "m.py"
    f.write_text("def f():\n    from fallmace.evaluation.report import markdown\n    import jax\n")
    assert imports(f) == ["fallmace.evaluation.report", "jax"]
    assert layer_of("fallmace.evaluation.report") > layer_of("fallmace.model.abstract")
