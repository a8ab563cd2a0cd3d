"""Every public function, class and method is documented, with all its parameters (numpydoc).

Public names are a module's ``__all__`` (else the names not starting with ``_``
that the module defines). A callable's docstring must exist, and every
parameter of its signature (except ``self``/``cls``, ``*args`` and ``**kwargs``)
must appear in the docstring's ``Parameters`` section. A class documents its
constructor's parameters in the class docstring (or in ``__init__``'s); for a
dataclass the fields are the constructor's parameters and may be listed under
``Attributes`` instead.
"""

import dataclasses
import importlib
import inspect
import pkgutil
import re

import pytest

import ccm_casadi

_SECTION = re.compile(r"^(\w[\w ]*)\n-{3,}\s*$", re.MULTILINE)


def sections(doc: str) -> dict:
    """``{title: body}`` of the numpydoc sections of a docstring."""
    doc = inspect.cleandoc(doc or "")
    heads = list(_SECTION.finditer(doc))
    out = {}
    for i, head in enumerate(heads):
        end = heads[i + 1].start() if i + 1 < len(heads) else len(doc)
        out[head.group(1).strip()] = doc[head.end():end]
    return out


def documented_names(doc: str, titles=("Parameters",)) -> set:
    """Names listed in the given sections (``a, b : type`` lists two names)."""
    names = set()
    for title, body in sections(doc).items():
        if title not in titles:
            continue
        for line in body.splitlines():
            if not line or line[0].isspace():
                continue  # a description line
            head = line.split(" : ")[0].split(":")[0]
            for name in head.split(","):
                names.add(name.strip().lstrip("*"))
    return names


def parameters(func) -> list:
    try:
        sig = inspect.signature(func)
    except (TypeError, ValueError):
        return []
    return [p.name for p in sig.parameters.values()
            if p.name not in ("self", "cls")
            and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]


def modules():
    yield ccm_casadi
    for info in pkgutil.iter_modules(ccm_casadi.__path__):
        yield importlib.import_module(f"ccm_casadi.{info.name}")


def public_names(module) -> list:
    if hasattr(module, "__all__"):
        return list(module.__all__)
    return [name for name, obj in vars(module).items() if not name.startswith("_")
            and getattr(obj, "__module__", None) == module.__name__]


def own_methods(cls):
    """Public methods, class methods, static methods and properties the class defines."""
    for name, attr in vars(cls).items():
        if name.startswith("_"):
            continue
        if isinstance(attr, property):
            yield name, attr.fget, True
        elif isinstance(attr, (staticmethod, classmethod)):
            yield name, attr.__func__, False
        elif inspect.isfunction(attr):
            yield name, attr, False


def collect():
    """``(qualified name, object, kind)`` of everything to check."""
    seen = set()
    for module in modules():
        for name in public_names(module):
            obj = getattr(module, name)
            if not (inspect.isfunction(obj) or inspect.isclass(obj)):
                continue  # constants such as __version__
            home = getattr(obj, "__module__", module.__name__)
            key = f"{home}.{obj.__qualname__}"
            if key in seen:
                continue  # re-exported (e.g. by the package's __init__)
            seen.add(key)
            if inspect.isfunction(obj):
                yield key, obj, "function"
                continue
            yield key, obj, "class"
            for meth_name, func, is_property in own_methods(obj):
                yield f"{key}.{meth_name}", func, "property" if is_property else "method"


ITEMS = list(collect())


def test_the_package_has_public_callables():
    assert len(ITEMS) > 50
    names = {name for name, _, _ in ITEMS}
    assert "ccm_casadi.model.load_model" in names
    assert "ccm_casadi.model.Model.affine_in_parameter" in names


@pytest.mark.parametrize("name, obj, kind", ITEMS, ids=[name for name, _, _ in ITEMS])
def test_public_callable_is_documented(name, obj, kind):
    doc = obj.__doc__
    if kind == "class" and doc is not None and dataclasses.is_dataclass(obj) \
            and doc.startswith(obj.__name__ + "("):
        doc = None  # the signature dataclasses writes when there is no docstring
    assert doc and doc.strip(), f"{name} has no docstring"
    if kind == "property":
        return
    if kind == "class":
        init = vars(obj).get("__init__")
        if init is None and not dataclasses.is_dataclass(obj):
            return  # the constructor is inherited (e.g. an exception)
        wanted = parameters(obj)
        titles = ("Parameters", "Attributes") if dataclasses.is_dataclass(obj) else \
            ("Parameters",)
        listed = documented_names(doc, titles)
        if init is not None and init.__doc__:
            listed |= documented_names(init.__doc__)
    else:
        wanted = parameters(obj)
        listed = documented_names(doc)
    missing = [p for p in wanted if p not in listed]
    assert not missing, f"{name}: parameters {missing} are not in the docstring's Parameters"
