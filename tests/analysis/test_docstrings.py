"""Every public function of station.analysis documents its parameters and return value in
numpydoc sections (``Parameters`` / ``Returns``, with units and array shapes), as photutils does.

Public: a module-level function, or a method of a module-level class, whose name does not start
with ``_``. A function without parameters (other than self / cls) needs no ``Parameters``; one
that returns nothing needs no ``Returns`` (``Yields`` stands for it in a generator). Properties
are attributes in numpydoc and keep their one-line docstring.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import station.analysis

ANALYSIS = Path(station.analysis.__file__).parent


_PARAMETERS = re.compile(r"^Parameters\n-{3,}$", re.M)
_RETURNS = re.compile(r"^(Returns|Yields)\n-{3,}$", re.M)
_FUNCTION = (ast.FunctionDef, ast.AsyncFunctionDef)


def _own_nodes(fn: ast.AST):
    """The nodes of `fn`'s body, not descending into nested functions, lambdas or classes."""
    stack = list(ast.iter_child_nodes(fn))
    while stack:
        node = stack.pop()
        yield node
        if not isinstance(node, (*_FUNCTION, ast.Lambda, ast.ClassDef)):
            stack.extend(ast.iter_child_nodes(node))


def _returns_value(fn: ast.FunctionDef) -> bool:
    if fn.returns is not None:
        return not (isinstance(fn.returns, ast.Constant) and fn.returns.value is None)
    return any(
        (isinstance(n, ast.Return) and n.value is not None)
        or isinstance(n, (ast.Yield, ast.YieldFrom))
        for n in _own_nodes(fn)
    )


def _takes_parameters(fn: ast.FunctionDef) -> bool:
    args = fn.args
    names = [a.arg for a in (*args.posonlyargs, *args.args, *args.kwonlyargs)]
    if names and names[0] in ("self", "cls"):
        names = names[1:]
    return bool(names or args.vararg or args.kwarg)


def _is_property(fn: ast.FunctionDef) -> bool:
    return any(
        isinstance(d, ast.Name) and d.id in ("property", "cached_property")
        for d in fn.decorator_list
    )


def _public_functions(tree: ast.Module):
    """(qualified name, node) of the public functions and public methods of public classes."""
    for node in tree.body:
        if isinstance(node, _FUNCTION) and not node.name.startswith("_"):
            yield node.name, node
        elif isinstance(node, ast.ClassDef) and not node.name.startswith("_"):
            for item in node.body:
                if isinstance(item, _FUNCTION) and not item.name.startswith("_"):
                    if not _is_property(item):
                        yield f"{node.name}.{item.name}", item


def missing_sections(source: str) -> list[str]:
    """``name: missing Parameters, Returns`` for each public function of `source` that lacks
    a section it needs."""
    found = []
    for name, fn in _public_functions(ast.parse(source)):
        doc = ast.get_docstring(fn) or ""
        missing = []
        if _takes_parameters(fn) and not _PARAMETERS.search(doc):
            missing.append("Parameters")
        if _returns_value(fn) and not _RETURNS.search(doc):
            missing.append("Returns")
        if missing:
            found.append(f"{name} (line {fn.lineno}): missing {', '.join(missing)}")
    return found


def test_the_check_sees_a_missing_section():
    source = '''
def documented(x_px):
    """Twice.

    Parameters
    ----------
    x_px : float
        A coordinate (px).

    Returns
    -------
    float
        Twice `x_px` (px).
    """
    return 2 * x_px


def no_returns(x_px):
    """Twice.

    Parameters
    ----------
    x_px : float
        A coordinate (px).
    """
    return 2 * x_px


class Public:
    def method(self, a):
        """No sections."""

    @property
    def value_px(self):
        """A property: an attribute."""
        return 1.0

    def _private(self, a):
        return a


def _private(a):
    return a
'''
    assert missing_sections(source) == [
        "no_returns (line 18): missing Returns",
        "Public.method (line 30): missing Parameters",
    ]


def test_public_analysis_functions_have_parameters_and_returns_sections():
    modules = sorted(p for p in ANALYSIS.glob("*.py"))
    assert len(modules) > 20
    missing = [
        f"{path.name}: {entry}"
        for path in modules
        for entry in missing_sections(path.read_text(encoding="utf-8"))
    ]
    assert not missing, "undocumented public functions:\n" + "\n".join(missing)
