"""The package's structure, read from its source: no import cycle between its modules, and no
module reaching into another's private names (a leading underscore) — each module is used through
the names it exports."""

import ast
import pathlib

import pytest

PACKAGE = pathlib.Path(__file__).resolve().parent.parent / "jaxparticles"


def _module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, pathlib.Path]:
    return {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


MODULES = _modules()


def _resolve(module: str, path: pathlib.Path, node: ast.ImportFrom) -> str:
    """The absolute name of the module an `ImportFrom` reads from."""
    if node.level == 0:
        return node.module or ""
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    base = package.split(".")
    if node.level > 1:
        base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _imports(module: str, path: pathlib.Path):
    """`(target module, imported name or None, aliases bound)` for every import in the file, at
    any depth (an import inside a function is still a dependency)."""
    tree = ast.parse(path.read_text(), str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, None, a.asname or a.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom):
            source = _resolve(module, path, node)
            for a in node.names:
                sub = f"{source}.{a.name}"
                if sub in MODULES:  # `from . import _failure`: a module
                    yield sub, None, a.asname or a.name
                else:
                    yield source, a.name, a.asname or a.name


def _graph():
    graph = {}
    for module, path in MODULES.items():
        deps = set()
        for target, _, _ in _imports(module, path):
            if target in MODULES and target != module and target != "jaxparticles":
                deps.add(target)
        graph[module] = deps
    return graph


def test_the_structure_reader_sees_every_module_and_its_imports():
    # The reader itself: it finds the modules, and reads a known dependency of each kind.
    assert {"jaxparticles._system", "jaxparticles._vector_field", "jaxparticles._solver.base"} <= set(MODULES)
    graph = _graph()
    assert "jaxparticles._vector_field" in graph["jaxparticles._system"]          # from ._vector_field import
    assert "jaxparticles._vector_field" in graph["jaxparticles._solver.base"]     # from .._vector_field import
    assert "jaxparticles._failure" in graph["jaxparticles._simulate"]             # from . import _failure


def test_the_package_has_no_import_cycle():
    graph = _graph()
    state, stack = {}, []

    def visit(node):
        state[node] = "open"
        stack.append(node)
        for dep in sorted(graph[node]):
            if state.get(dep) == "open":
                cycle = stack[stack.index(dep):] + [dep]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if dep not in state:
                visit(dep)
        stack.pop()
        state[node] = "done"

    for module in sorted(graph):
        if module not in state:
            visit(module)


def _private(name: str | None) -> bool:
    return name is not None and name.startswith("_") and not name.startswith("__")


def test_no_module_imports_another_modules_private_names():
    bad = []
    for module, path in MODULES.items():
        own_modules = {}
        for target, name, alias in _imports(module, path):
            if target not in MODULES:
                continue
            if _private(name):
                bad.append(f"{module}: from {target} import {name}")
            if name is None:
                own_modules[alias] = target
        # `_constraints._linearise` through an imported module is the same reach.
        for node in ast.walk(ast.parse(path.read_text())):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                    and node.value.id in own_modules and _private(node.attr)):
                bad.append(f"{module}: {node.value.id}.{node.attr}")
    assert not bad, "private names used across modules:\n" + "\n".join(sorted(set(bad)))


def test_every_public_object_has_a_docstring_of_its_own():
    # equinox gives a Module without a docstring its signature as one ("Sphere(center, ...)"):
    # every public class and function says what it is instead.
    import jaxparticles as jp

    missing = []
    for name in dir(jp):
        obj = getattr(jp, name)
        if name.startswith("_") or not (isinstance(obj, type) or callable(obj)) or isinstance(obj, type(jp)):
            continue
        doc = (obj.__doc__ or "").strip()
        if not doc or doc.startswith(f"{name}("):
            missing.append(name)
    assert not missing, f"no docstring: {missing}"
    for collider in (jp.Plane, jp.Sphere, jp.Box, jp.SDF):  # the contact keywords, with units
        assert "**Arguments:**" in collider.__doc__ and "`stiffness`" in collider.__doc__ and "N/m" in collider.__doc__
