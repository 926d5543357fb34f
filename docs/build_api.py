"""Build the API reference from the docstrings with pdoc, and fail on a broken reference.

    python docs/build_api.py [--out build/api]        # what `make docs` runs

Why pdoc: it needs no configuration and no page per module (it imports the packages and
renders every public module, class and function), it reads the Google-style sections
(``Args:``, ``Returns:``, ``Attributes:``) and the reStructuredText roles the docstrings
use (``:class:`...```, ``:func:`...```), and it links every reference it can resolve.
mkdocstrings would give the same pages through an mkdocs site with a page per module to
keep in step with the code.

What pdoc does not do is complain: a reference it cannot resolve is left as plain code.
So before rendering, this script reads every docstring of the documented modules from
their source (the module's, each class's and function's, and an attribute's string after
its assignment), takes every role reference in them (``:mod:``, ``:class:``, ``:func:``,
``:meth:``, ``:attr:``, ``:data:``, ``:exc:``, ...) and looks its target up as Sphinx
would: relative to the package (``.x``), in the enclosing classes, in the module's
namespace, as an absolute dotted path (dataclass and NamedTuple fields and attributes set
in ``__init__`` count). A target that names nothing is a broken reference. After
rendering, every local link of the pages must reach a file; a link pdoc made to a section
it does not render (a member inherited from another package's class, a private base) is
turned into plain text. A broken reference or a dead file link ends the build with status
1 and one line each; ``tests/docs/test_api_reference.py`` runs the same build.

Private modules and names (a part starting with ``_``) are not documented; a reference to
one is held to exist, not to be linked. Sphinx's ``~`` (show the last part) is dropped so
that pdoc links the full name.
"""

from __future__ import annotations

import argparse
import ast
import builtins
import contextlib
import html
import importlib
import inspect
import pkgutil
import re
import sys
import warnings
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("envs", "planners", "calibration", "hyplan", "viewer")
"""The packages documented, in the order of the index page (the layout in README.md)."""

_ROLE = re.compile(r"(?P<py>:py)?:(?P<kind>mod|func|data|const|class|meth|attr|exc|obj):"
                   r"`(?P<target>[^`]+)`")
_HREF = re.compile(r"""(?:href|src)="([^"]+)\"""")
_ID = re.compile(r"""\bid="([^"]+)\"""")


@dataclass
class Report:
    """What one build found: the references to nothing and the dead links."""

    modules: list[str] = field(default_factory=list)
    references: int = 0
    unresolved: list[tuple[str, str]] = field(default_factory=list)  # (module:object, target)
    dead_links: list[tuple[str, str]] = field(default_factory=list)  # (page, href)
    unlinked: int = 0  # links to sections pdoc does not render, made plain text

    @property
    def ok(self) -> bool:
        return not self.unresolved and not self.dead_links

    def lines(self) -> list[str]:
        out = [f"{mod}: unresolved reference `{target}`" for mod, target in self.unresolved]
        out += [f"{page}: dead link {href}" for page, href in self.dead_links]
        return out


def public_modules(packages: Iterable[str] = PACKAGES) -> list[str]:
    """Every module of ``packages`` whose dotted name has no part starting with ``_``."""
    names = []
    for pkg in packages:
        mod = importlib.import_module(pkg)
        names.append(pkg)
        for info in pkgutil.walk_packages(mod.__path__, prefix=f"{pkg}."):
            if not any(part.startswith("_") for part in info.name.split(".")):
                names.append(info.name)
    return names


def _bind_lazy_exports(module_names: Iterable[str]) -> None:
    """Put lazily exported names into their module's ``__dict__`` before pdoc reads it.

    ``envs`` loads ``CTS2Env`` on first use (a module ``__getattr__``: the simulator does
    not pay torch's import); pdoc only looks in ``__dict__`` and would leave it out.
    """
    for name in module_names:
        mod = importlib.import_module(name)
        for export in getattr(mod, "__all__", ()):
            if export not in vars(mod):
                with contextlib.suppress(AttributeError):  # pdoc warns about it by name
                    setattr(mod, export, getattr(mod, export))


def _role_target(target: str) -> str | None:
    """The object a role names (Sphinx syntax), or None where it asks for no link."""
    target = target.strip()
    if target.startswith("!"):
        return None
    explicit = re.fullmatch(r"(?s).*<(.+)>", target)  # :class:`title <target>`
    if explicit:
        target = explicit.group(1)
    return target.lstrip("~").removesuffix("()")


def build(out: Path, modules: list[str] | None = None) -> Report:
    """Render ``modules`` (default: every public module) into ``out``; check references."""
    import pdoc
    import pdoc.docstrings
    import pdoc.render

    report = Report(modules=modules or public_modules())
    _bind_lazy_exports(report.modules)
    for name in report.modules:
        for where, target in role_references(name):
            report.references += 1
            if not resolves(target, name, where):
                report.unresolved.append((f"{name}:{where}" if where else name, target))
    original_rst = pdoc.docstrings.rst

    def rst(contents: str, source_file: Path | None) -> str:
        # Sphinx's "~" (show the last part only) would be printed by pdoc: drop it, so
        # that pdoc links the name; a "!" (no link) becomes plain code.
        def plain(m: re.Match[str]) -> str:
            target = _role_target(m["target"])
            if target is None:
                return f"``{m['target'].lstrip('!')}``"
            return f":{m['kind']}:`{target}`"

        return original_rst(_ROLE.sub(plain, contents), source_file)

    pdoc.docstrings.rst = rst
    pdoc.docstrings.convert.cache_clear()
    try:
        pdoc.render.configure(docformat="google", show_source=False,
                              footer_text="HyPlan API reference")
        with warnings.catch_warnings():
            # pdoc warns where it cannot evaluate an annotation that names a type imported
            # only under TYPE_CHECKING (the signature is still shown as written), and
            # where a module is named twice: we name every module, pdoc also walks the
            # packages; one page each is what we want.
            warnings.filterwarnings("ignore", message="Error parsing type annotation")
            warnings.filterwarnings("ignore", message="The module specification")
            pdoc.pdoc(*report.modules, output_directory=out)
    finally:
        pdoc.docstrings.rst = original_rst
        pdoc.docstrings.convert.cache_clear()
    report.unlinked = unlink_dead_anchors(out)
    report.dead_links = dead_links(out)
    return report


def _docstrings(tree: ast.Module) -> Iterable[tuple[str, str]]:
    """``(qualname, text)`` of every docstring pdoc shows: the module's, each class's and
    function's, and the string after an assignment (an attribute's docstring)."""

    def walk(body: list[ast.stmt], scope: str) -> Iterable[tuple[str, str]]:
        for prev, stmt in zip([None, *body], body, strict=False):
            if isinstance(stmt, ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
                qual = f"{scope}.{stmt.name}" if scope else stmt.name
                doc = ast.get_docstring(stmt, clean=False)
                if doc:
                    yield qual, doc
                if isinstance(stmt, ast.ClassDef):
                    yield from walk(stmt.body, qual)
            elif (isinstance(stmt, ast.Expr) and isinstance(stmt.value, ast.Constant)
                  and isinstance(stmt.value.value, str)
                  and isinstance(prev, ast.Assign | ast.AnnAssign)):
                yield scope, stmt.value.value

    doc = ast.get_docstring(tree, clean=False)
    if doc:
        yield "", doc
    yield from walk(tree.body, "")


def role_references(module_name: str) -> list[tuple[str, str]]:
    """``(qualname of the documented object, target)`` of every role in the module's own
    docstrings (read from its source, so docstrings inherited from other packages' classes
    are not ours to check)."""
    mod = importlib.import_module(module_name)
    source = Path(mod.__file__ or "")
    if source.suffix != ".py":
        return []
    out = []
    for where, text in _docstrings(ast.parse(source.read_text(encoding="utf-8"))):
        for m in _ROLE.finditer(text):
            target = _role_target(m["target"])
            if target is not None:
                out.append((where, target))
    return out


def _import_path(dotted: str) -> bool:
    """Whether ``dotted`` names a module, or an attribute chain of one."""
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj: Any = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        return _has_chain(obj, parts[i:])
    return False


def _has_member(obj: Any, name: str) -> bool:
    """An attribute, or a field a class declares but does not set on itself (dataclass and
    NamedTuple fields without a default, annotations, ``self.name = ...`` in a method)."""
    if hasattr(obj, name):
        return True
    if not inspect.isclass(obj):
        return False
    for cls in obj.__mro__:
        if name in getattr(cls, "__dataclass_fields__", {}) or name in vars(cls).get(
                "__annotations__", {}):
            return True
        try:
            src = inspect.getsource(cls)
        except (OSError, TypeError):
            continue
        if re.search(rf"\bself\.{re.escape(name)}\s*(:[^=]*)?=", src):
            return True
    return False


def _has_chain(obj: Any, parts: list[str]) -> bool:
    for i, part in enumerate(parts):
        if not _has_member(obj, part):
            return False
        if i < len(parts) - 1:
            try:
                obj = getattr(obj, part)
            except AttributeError:
                return False
    return True


def resolves(target: str, module_name: str, where: str) -> bool:
    """Whether the role target names something, as Sphinx would look it up: relative to
    the package (``.x``), in the enclosing classes of the documented object, in the
    module's namespace, among the builtins, or as an absolute dotted path."""
    mod = importlib.import_module(module_name)
    if target.startswith("."):
        package = module_name if hasattr(mod, "__path__") else module_name.rpartition(".")[0]
        rest = target[1:]
        while rest.startswith("."):
            rest = rest[1:]
            package = package.rpartition(".")[0]
        return _import_path(f"{package}.{rest}")
    parts = target.split(".")
    scope = where.split(".") if where else []
    for i in range(len(scope), 0, -1):  # the enclosing classes, innermost first
        obj: Any = mod
        if not _has_chain(obj, scope[:i]):
            continue
        for p in scope[:i]:
            obj = getattr(obj, p)
        if inspect.isclass(obj) and _has_chain(obj, parts):
            return True
    if _has_chain(mod, parts) or (hasattr(builtins, parts[0]) and _has_chain(builtins, parts)):
        return True
    return _import_path(target)


def unlink_dead_anchors(out: Path) -> int:
    """Turn links to ``#anchors`` a page does not have into plain text; how many.

    pdoc links a name it knows even where it renders no section for it: a member
    inherited from a class of another package (``CTS2Env.set_seed`` from TorchRL's
    ``EnvBase``) or a private base class. The reference check above has already held the
    name to exist; only the link has nowhere to go.
    """
    count = 0
    link = re.compile(r'<a href="(?P<file>[^"#]*)#(?P<anchor>[^"]+)">(?P<text>.*?)</a>', re.S)
    ids: dict[Path, set[str]] = {}
    for page in sorted(out.rglob("*.html")):
        text = page.read_text(encoding="utf-8")

        def fix(m: re.Match[str], page: Path = page) -> str:
            nonlocal count
            target = (page.parent / m["file"]).resolve() if m["file"] else page
            if not target.is_file() or target.suffix != ".html":
                return m[0]  # a missing file stays, and fails the check below
            if target not in ids:
                ids[target] = set(_ID.findall(target.read_text(encoding="utf-8")))
            if html.unescape(m["anchor"]) in ids[target]:
                return m[0]
            count += 1
            return m["text"]

        fixed = link.sub(fix, text)
        if fixed != text:
            page.write_text(fixed, encoding="utf-8")
    return count


def dead_links(out: Path) -> list[tuple[str, str]]:
    """Local links of the pages under ``out`` whose file or ``#anchor`` does not exist."""
    ids: dict[Path, set[str]] = {}

    def anchors(page: Path) -> set[str]:
        if page not in ids:
            ids[page] = set(_ID.findall(page.read_text(encoding="utf-8")))
        return ids[page]

    dead = []
    for page in sorted(out.rglob("*.html")):
        for href in _HREF.findall(page.read_text(encoding="utf-8")):
            href = html.unescape(href)
            if (re.match(r"^[a-z][a-z0-9+.-]*:", href) or href.startswith("//")
                    or "${" in href):
                continue  # http:, https:, data:, ...; the search script's URL template
            path, _, anchor = href.partition("#")
            target = (page.parent / path).resolve() if path else page
            if not target.is_file() or (anchor and target.suffix == ".html"
                                        and anchor not in anchors(target)):
                dead.append((str(page.relative_to(out)), href))
    return dead


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Build the API reference (pdoc); check its links.")
    p.add_argument("--out", type=Path, default=ROOT / "build" / "api")
    args = p.parse_args(argv)
    report = build(args.out)
    for line in report.lines():
        print(line, file=sys.stderr)
    status = "ok" if report.ok else f"{len(report.lines())} broken"
    print(f"API reference: {len(report.modules)} modules, {report.references} role "
          f"references, {status}; open {args.out / 'index.html'}")
    return 0 if report.ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
