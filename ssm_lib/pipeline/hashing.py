"""Code hashes per stage: a stage's notebook, the ``ssm_lib`` modules it imports and the versions
of the third-party distributions those import, read from the sources with ``ast``.

A stage's code is what its notebook runs to make its entry: the notebook itself, the ``ssm_lib`` modules reached by
following ``import ssm_lib.x`` and ``from ssm_lib.x import y`` (``y`` may be a submodule;
relative imports too; imports inside functions count, since they run when the function does) from
the notebook's code cells through every module they reach, with the package ``__init__`` modules
on the way (Python runs them), and the third-party distributions imported anywhere in that
closure, mapped from top-level import names to distributions by
:func:`importlib.metadata.packages_distributions`. A comment in a module no stage imports
re-runs nothing; one in ``ssm_lib.geometry.gsdf`` re-runs the stages whose notebooks reach it (and,
through their changed entry ids, the stages that read their entries).

Pictures are the product of the stages that draw (``figures``, ``explorer``: ``Stage.draws``);
the other notebooks only show quick looks with ``ssm_lib.viz`` beside the data they write, and
write no picture into their entries. For them the drawing package is not followed: a change in a
figure's code re-runs only the stages that draw. The pictures in such an entry's executed
notebook are those of the code that ran it; meta.json records that code under ``code.views``.

The entry id (:func:`entry_id`) is the shortened sha256 of canonical JSON of {stage, parameters,
inputs, code_hash}, where ``code_hash`` is :attr:`StageCode.hash`.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import importlib.metadata
import json
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ssm_lib.io.canonical import canonical_json

__all__ = [
    "ID_LENGTH",
    "PACKAGE_DIR",
    "CodeHashError",
    "ImportGraph",
    "StageCode",
    "code_hash",
    "entry_id",
    "notebook_code",
    "stage_code",
]

ID_LENGTH = 16
#: the ``ssm_lib`` folder this module belongs to (the default package to hash)
PACKAGE_DIR = Path(__file__).resolve().parents[1]


class CodeHashError(ValueError):
    """A notebook or module could not be read or parsed; the message says which and why."""


def entry_id(
    stage: str, parameters: Mapping[str, Any], inputs: Mapping[str, str], code_hash: str
) -> str:
    """Entry id: first 16 hex chars of the sha256 of
    canonical_json({stage, parameters, inputs, code_hash})."""
    payload = {
        "stage": stage,
        "parameters": dict(parameters),
        "inputs": dict(inputs),
        "code_hash": code_hash,
    }
    return hashlib.sha256(canonical_json(payload).encode("utf-8")).hexdigest()[:ID_LENGTH]


# --------------------------------------------------------------------------- notebooks
def _notebook_cells(notebook_path: Path) -> list[dict[str, str]]:
    """A ``.ipynb``'s cells as {cell_type, source}, without papermill's injected cell."""
    try:
        nb = json.loads(Path(notebook_path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CodeHashError(
            f"cannot read notebook {notebook_path}: {e}; is it a valid .ipynb?"
        ) from None
    cells = []
    for cell in nb.get("cells", []):
        tags = cell.get("metadata", {}).get("tags", [])
        if "injected-parameters" in tags:
            continue
        src = cell.get("source", "")
        cells.append(
            {
                "cell_type": cell.get("cell_type", ""),
                "source": "".join(src) if isinstance(src, list) else str(src),
            }
        )
    return cells


def notebook_code(notebook_path: str | Path) -> tuple[str, list[str]]:
    """(sha256 hex of the notebook's code, its code as a list of Python sources).

    An ``.ipynb`` counts by its cells' types and sources (outputs, execution counts, metadata
    and papermill's ``injected-parameters`` cell are ignored, so re-executing it keeps the hash);
    its code is its code cells. Any other notebook source (a jupytext percent script ``.py``)
    counts by its bytes and is its own code.
    """
    path = Path(notebook_path)
    if path.suffix == ".ipynb":
        cells = _notebook_cells(path)
        digest = hashlib.sha256(canonical_json(cells).encode("utf-8")).hexdigest()
        return digest, [c["source"] for c in cells if c["cell_type"] == "code"]
    try:
        data = path.read_bytes()
    except OSError as e:
        raise CodeHashError(f"cannot read notebook {path}: {e}") from None
    return hashlib.sha256(data).hexdigest(), [data.decode("utf-8", errors="replace")]


def _parse(source: str, where: str) -> ast.Module:
    """Parse Python source; IPython's line magics and shell escapes (``%...``, ``!...``) in a
    notebook cell are read as ``pass``."""
    try:
        return ast.parse(source)
    except SyntaxError:
        pass
    lines = []
    for line in source.splitlines():
        stripped = line.lstrip()
        lines.append(
            line[: len(line) - len(stripped)] + "pass" if stripped.startswith(("%", "!")) else line
        )
    try:
        return ast.parse("\n".join(lines))
    except SyntaxError as e:
        raise CodeHashError(
            f"cannot parse {where} (line {e.lineno}: {e.msg}): its imports "
            "decide its stage's code hash; fix the syntax"
        ) from None


def _imports(
    tree: ast.AST, module: str | None, is_package: bool
) -> list[tuple[str, tuple[str, ...]]]:
    """(absolute module, names imported from it) of every import in ``tree``, also inside
    functions and classes; relative imports are resolved against ``module``."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, ()) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                if module is None:
                    continue  # a notebook has no package to be relative to
                parts = module.split(".")
                keep = len(parts) - node.level + (1 if is_package else 0)
                if keep <= 0:
                    continue
                base = ".".join(parts[:keep] + ([base] if base else []))
            if base:
                out.append((base, tuple(a.name for a in node.names if a.name != "*")))
    return out


# --------------------------------------------------------------------------- third party
@functools.lru_cache(maxsize=1)
def _top_level_distributions() -> dict[str, tuple[str, ...]]:
    return {
        top: tuple(sorted(set(dists)))
        for top, dists in importlib.metadata.packages_distributions().items()
    }


@functools.cache
def _version(distribution: str) -> str | None:
    try:
        return importlib.metadata.version(distribution)
    except importlib.metadata.PackageNotFoundError:
        return None


def distribution_versions(top_level_names: Iterable[str]) -> dict[str, str | None]:
    """{distribution: version} for third-party top-level import names, sorted by distribution; a
    name no installed distribution provides is kept under its own name with version None."""
    out: dict[str, str | None] = {}
    for top in set(top_level_names):
        dists = _top_level_distributions().get(top)
        if not dists:
            out[top] = None
        for dist in dists or ():
            out[dist] = _version(dist)
    return dict(sorted(out.items()))


# --------------------------------------------------------------------------- the import graph
class ImportGraph:
    """The import graph of one package folder (``ssm_lib`` by default, or a copy of it): which of
    its modules a piece of code loads, and which third-party top-level names they import.

    Each module file is read and parsed once per graph; build one graph per plan.
    """

    def __init__(self, package_dir: str | Path | None = None):
        self.package_dir = Path(package_dir if package_dir is not None else PACKAGE_DIR).resolve()
        self.package = self.package_dir.name
        self._files: dict[str, Path | None] = {}
        self._direct: dict[str, tuple[frozenset[str], frozenset[str]]] = {}
        self._data: dict[str, bytes] = {}

    def module_file(self, name: str) -> Path | None:
        """The file of module ``name`` (``pkg/__init__.py`` for a package), None if the package
        has no such module."""
        if name not in self._files:
            parts = name.split(".")
            path = None
            if parts[0] == self.package:
                base = self.package_dir.joinpath(*parts[1:])
                for cand in (base / "__init__.py", base.with_name(base.name + ".py")):
                    if cand.is_file():
                        path = cand
                        break
            self._files[name] = path
        return self._files[name]

    def _loaded(self, module: str, names: tuple[str, ...]) -> tuple[set[str], set[str]]:
        """Package modules and third-party top-level names that ``from module import names``
        (or ``import module``) loads: the module, its parent packages, and the names that are
        submodules."""
        top = module.split(".")[0]
        if top != self.package:
            std = top in sys.stdlib_module_names or top in sys.builtin_module_names
            return set(), (set() if std else {top})
        parts = module.split(".")
        loaded = {".".join(parts[:i]) for i in range(1, len(parts) + 1)}
        loaded |= {f"{module}.{n}" for n in names}
        return {m for m in loaded if self.module_file(m) is not None}, set()

    def _code_imports(
        self, trees: Iterable[ast.AST], module: str | None = None, is_package: bool = False
    ) -> tuple[set[str], set[str]]:
        mods: set[str] = set()
        third: set[str] = set()
        for tree in trees:
            for target, names in _imports(tree, module, is_package):
                m, t = self._loaded(target, names)
                mods |= m
                third |= t
        return mods, third

    def direct(self, module: str) -> tuple[frozenset[str], frozenset[str]]:
        """(package modules, third-party top-level names) imported by ``module`` itself."""
        if module not in self._direct:
            path = self.module_file(module)
            if path is None:
                raise CodeHashError(f"{module} is not a module of {self.package_dir}")
            data = path.read_bytes()
            self._data[module] = data
            tree = _parse(data.decode("utf-8"), str(path))
            mods, third = self._code_imports([tree], module, path.name == "__init__.py")
            mods.discard(module)
            self._direct[module] = (frozenset(mods), frozenset(third))
        return self._direct[module]

    def closure(
        self, sources: Iterable[str], where: str = "<code>", skip: Iterable[str] = ()
    ) -> tuple[list[str], list[str]]:
        """(package modules, third-party top-level names), each sorted, that running the Python
        ``sources`` (e.g. a notebook's code cells) imports, transitively. Modules in the
        packages ``skip`` (dotted names: the package and everything under it) are neither
        included nor followed."""
        skip = tuple(skip)
        trees = [_parse(src, f"{where} (code cell {i})") for i, src in enumerate(sources)]
        todo, third = self._code_imports(trees)
        seen: set[str] = set()
        while todo:
            m = todo.pop()
            if m in seen or _within(m, skip):
                continue
            seen.add(m)
            mods, tops = self.direct(m)
            todo |= mods - seen
            third |= tops
        return sorted(seen), sorted(third)

    def module_hash(self, module: str) -> str:
        """sha256 hex of a module file's bytes."""
        self.direct(module)
        return hashlib.sha256(self._data[module]).hexdigest()


def _within(module: str, packages: tuple[str, ...]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in packages)


# --------------------------------------------------------------------------- a stage's code
#: the package that draws: a stage whose product is not a drawing only shows pictures with it
VIEW_PACKAGES = ("ssm_lib.viz",)


@dataclass(frozen=True)
class StageCode:
    """What a stage's code hash covers, and the hash.

    ``notebook``: the notebook's file name and the sha256 of its code (:func:`notebook_code`);
    ``modules``: {package module: sha256 of its file}, the notebook's import closure;
    ``packages``: {third-party distribution: version} imported anywhere in that closure;
    ``views``: for a stage whose product is data, the modules reached only through
    :data:`VIEW_PACKAGES` (the pictures its notebook shows), recorded but not hashed.
    """

    notebook: str
    notebook_sha256: str
    modules: dict[str, str] = field(default_factory=dict)
    packages: dict[str, str | None] = field(default_factory=dict)
    views: dict[str, str] = field(default_factory=dict)

    @property
    def hash(self) -> str:
        """sha256 hex of canonical JSON of {notebook sha256, modules, packages} (the notebook's
        file name is not part of it)."""
        payload = {
            "notebook": self.notebook_sha256,
            "modules": self.modules,
            "packages": self.packages,
        }
        return hashlib.sha256(canonical_json(payload).encode("utf-8")).hexdigest()

    def record(self) -> dict[str, Any]:
        """What meta.json keeps under ``code``, so ``ssm status`` can name what changed."""
        out = {
            "notebook": {self.notebook: self.notebook_sha256},
            "modules": dict(self.modules),
            "packages": dict(self.packages),
        }
        if self.views:
            out["views"] = dict(self.views)
        return out


def stage_code(
    notebook_path: str | Path,
    package_dir: str | Path | None = None,
    graph: ImportGraph | None = None,
    draws: bool = True,
) -> StageCode:
    """A stage's code: its notebook, the modules of ``package_dir`` (default: this ``ssm_lib``)
    that the notebook imports transitively, and the versions of the third-party distributions
    those import. Pass ``graph`` to share parsed modules between stages.

    ``draws=False`` (a stage whose entry holds data, not pictures): the drawing package
    (:data:`VIEW_PACKAGES`) is not followed, so a change in a figure's code does not re-run
    the stages before the ones that draw; what it reaches is kept in ``views``."""
    graph = graph if graph is not None else ImportGraph(package_dir)
    digest, sources = notebook_code(notebook_path)
    skip = () if draws else VIEW_PACKAGES
    modules, third = graph.closure(sources, str(notebook_path), skip=skip)
    views: dict[str, str] = {}
    if skip:
        shown, _ = graph.closure(sources, str(notebook_path))
        views = {m: graph.module_hash(m) for m in shown if m not in modules}
    return StageCode(
        Path(notebook_path).name,
        digest,
        {m: graph.module_hash(m) for m in modules},
        distribution_versions(third),
        views,
    )


def code_hash(
    notebook_path: str | Path, package_dir: str | Path | None = None, draws: bool = True
) -> str:
    """The code hash of a stage (:attr:`StageCode.hash` of :func:`stage_code`)."""
    return stage_code(notebook_path, package_dir, draws=draws).hash


def changes(old: Mapping[str, Any] | None, new: StageCode) -> list[str]:
    """What differs between a ``code`` record from meta.json and ``new``: the notebook's file name,
    the modules changed, added or dropped, and ``distribution old -> new`` versions; [] when the
    record is missing or says nothing different."""
    if not isinstance(old, Mapping):
        return []
    rec = new.record()
    out = []
    if old.get("notebook") != rec["notebook"]:
        out.append(new.notebook)
    om, nm = old.get("modules") or {}, rec["modules"]
    out += [m for m in sorted(set(om) | set(nm)) if om.get(m) != nm.get(m)]
    op, np_ = old.get("packages") or {}, rec["packages"]
    out += [
        f"{d} {op.get(d)} -> {np_.get(d)}"
        for d in sorted(set(op) | set(np_))
        if op.get(d) != np_.get(d)
    ]
    return out
