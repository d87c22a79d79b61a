"""The arrows point one way (DESIGN.md §8), and only ``jaxfusion._xla`` reaches below JAX's
public API.  Read from the source (imports as written), so it holds whatever is installed."""

import ast
import pathlib

import pytest

PACKAGE = pathlib.Path(__file__).parent.parent / "jaxfusion"

# What each part of the package may import from jaxfusion (besides itself and the shared
# leaf modules below).  robot <- sim, robot <- models <- filters <- tuning <- studies <- cli.
LEAVES = {
    "_types", "_checks", "_columns", "_files", "_linalg", "_vectorised", "_batching",
    "_monte_carlo", "_platform", "ssm",
}  # fmt: skip
ALLOWED = {
    "robot": set(),
    "sim": {"robot"},
    "models": {"robot"},
    "filters": {"_xla"},
    "tuning": {"filters"},
    "calibration": {"robot", "sim", "models", "filters", "io"},
    "io": set(),
    "studies": {"robot", "sim", "models", "filters", "tuning", "calibration", "io"},
    "cli": {"robot", "sim", "models", "filters", "tuning", "calibration", "io", "studies"},
}
PRIVATE_JAX = ("jax._src", "jaxlib.mlir", "jax.interpreters", "jax.extend")


def _modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        yield path, parts


def _imports(path, parts):
    """Absolute dotted names of everything ``path`` imports."""
    package = parts[:-1]  # a module's package; an __init__'s is its own folder
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = list(package[: len(package) - node.level + 1]) if node.level else []
            mod = ".".join([*base, node.module] if node.module else base)
            yield mod
            yield from (f"{mod}.{a.name}" for a in node.names)


def _part(name: str) -> str | None:
    bits = name.split(".")
    return bits[1] if bits[0] == "jaxfusion" and len(bits) > 1 else None


@pytest.mark.parametrize("path,parts", list(_modules()), ids=lambda v: getattr(v, "name", ""))
def test_imports_follow_the_layering(path, parts):
    if len(parts) < 2 or parts[1] == "__init__" or parts[1] == "__main__":
        return  # the package's public face imports everything
    own = parts[1]
    for name in _imports(path, parts):
        if name.split(".")[0] in ("jax", "jaxlib") and name.startswith(PRIVATE_JAX):
            assert own == "_xla", f"{path}: imports {name}; only jaxfusion/_xla/ may"
        target = _part(name)
        if target is None or target == own or target in LEAVES:
            continue
        if own in LEAVES or own == "_xla":
            assert target in LEAVES, f"{path} (a shared leaf) imports jaxfusion.{target}"
            continue
        assert target in ALLOWED[own], f"{path}: {own} imports jaxfusion.{target}"


def test_the_check_sees_relative_imports():
    ekf = PACKAGE / "filters" / "_ekf.py"
    names = set(_imports(ekf, ("jaxfusion", "filters", "_ekf")))
    assert "jaxfusion._xla" in names and "jaxfusion.ssm" in names


def test_no_public_name_shadows_a_module_of_its_package():
    """``jaxfusion.filters.ekf`` is the function and ``import jaxfusion.filters.ekf`` fails,
    rather than a module and a function answering to the same name (mock.patch, :mod:)."""
    import importlib
    import inspect
    import pkgutil

    import jaxfusion

    packages = ["jaxfusion"] + [
        i.name for i in pkgutil.walk_packages(jaxfusion.__path__, "jaxfusion.") if i.ispkg
    ]
    clashes = []
    for name in packages:
        pkg = importlib.import_module(name)
        for sub in pkgutil.iter_modules(pkg.__path__):
            obj = getattr(pkg, sub.name, None)
            if obj is not None and not inspect.ismodule(obj):
                clashes.append(f"{name}.{sub.name}")
    assert len(packages) > 8 and not clashes
