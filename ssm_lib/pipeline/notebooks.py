"""The stage notebooks' sources: jupytext percent scripts read as notebooks, and the parameters
cell that declares each stage's parameters (names, typed defaults, help)."""

from __future__ import annotations

import ast
import io
import json
import re
import tokenize
from dataclasses import dataclass
from pathlib import Path

#: the types a parameter may have: what ``-p stage.name=value`` and YAML can give
PARAMETER_TYPES = {"str": str, "int": int, "float": float, "bool": bool}
KERNELSPEC = {"name": "python3", "display_name": "Python 3", "language": "python"}


class NotebookError(ValueError):
    """A stage notebook cannot be read, or its parameters cell is not what the runner needs;
    the message names the file and line and says how to write it."""


@dataclass(frozen=True)
class Parameter:
    """One line of a parameters cell: ``name: type = default  # help``."""

    name: str
    type: type
    default: str | int | float | bool
    help: str


def load_notebook(path: str | Path):
    """The notebook a stage source is, as an ``nbformat.NotebookNode`` ready for papermill.

    A ``.py`` file is read as a jupytext percent script (its ``# %% tags=["parameters"]`` cell
    keeps its tag); the cells get stable ids (``cell-00``, ...) so an executed notebook is the
    same byte for byte from one run to the next. An ``.ipynb`` is read as it is.
    """
    import nbformat

    path = Path(path)
    try:
        if path.suffix == ".py":
            import jupytext

            nb = jupytext.read(path, fmt="py:percent")
            nb.metadata.pop("jupytext", None)
            nb.metadata.setdefault("kernelspec", dict(KERNELSPEC))
            for k, cell in enumerate(nb.cells):
                cell.id = f"cell-{k:02d}"
            return nb
        return nbformat.read(path, as_version=4)
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise NotebookError(f"cannot read the notebook {path}: {exc}") from None


def _tags(marker_options: str) -> list[str]:
    """The tags of a percent cell marker's options (``# %% [markdown] tags=["a", "b"]``)."""
    found = re.search(r"tags\s*=\s*(\[[^\]]*\])", marker_options)
    if not found:
        return []
    try:
        return [str(t) for t in json.loads(found.group(1))]
    except json.JSONDecodeError:
        return []


def parameters_cell(path: str | Path) -> str:
    """The source of the one cell tagged ``parameters`` of a stage notebook: read straight from
    the text of a ``.py`` percent script (a cell runs from its ``# %%`` marker to the next), or
    from the cells of an ``.ipynb``, so the stage table needs neither jupytext nor nbformat.
    None, or more than one, is an error: papermill injects after the first and ignores the
    others."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise NotebookError(f"cannot read the notebook {path}: {exc}") from None
    tagged: list[str] = []
    if path.suffix == ".py":
        cell: list[str] | None = None
        for line in text.splitlines():
            marker = re.match(r"#\s*%%(?!%)(.*)$", line)
            if marker:
                cell = [] if "parameters" in _tags(marker.group(1)) else None
                if cell is not None:
                    tagged.append(cell)  # filled in place below
            elif cell is not None:
                cell.append(line)
        sources = ["\n".join(c).rstrip() for c in tagged]  # as jupytext: no trailing blanks
    else:
        try:
            cells = json.loads(text).get("cells", [])
        except (json.JSONDecodeError, AttributeError) as exc:
            raise NotebookError(f"cannot read the notebook {path}: {exc}") from None
        sources = [
            "".join(c.get("source", ""))
            for c in cells
            if "parameters" in c.get("metadata", {}).get("tags", [])
        ]
    if len(sources) != 1:
        raise NotebookError(
            f"{path} has {len(sources)} cells tagged parameters: it needs "
            "exactly one (in a .py source, the cell opened by "
            '# %% tags=["parameters"])'
        )
    return sources[0]


def parse_parameters(source: str, where: str = "the parameters cell") -> dict[str, Parameter]:
    """Each ``name: type = literal  # help`` line of a parameters cell, in order.

    Every statement must be such an annotated assignment, the type one of str, int, float,
    bool, the default a literal of that type and the help a comment on the same line: anything
    else is a :class:`NotebookError` naming the line.
    """
    try:
        tree = ast.parse(source)
    except SyntaxError as exc:
        raise NotebookError(f"{where}, line {exc.lineno}: {exc.msg}") from None
    comments = {
        tok.start[0]: tok.string.lstrip("#").strip()
        for tok in tokenize.generate_tokens(io.StringIO(source).readline)
        if tok.type == tokenize.COMMENT
    }
    example = "write it as  n_xi: int = 100  # grid points around the vessel"
    out: dict[str, Parameter] = {}
    for node in tree.body:
        line = f"{where}, line {node.lineno}"
        if not (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and node.value is not None
        ):
            raise NotebookError(
                f"{line}: `{ast.get_source_segment(source, node)}` is not a "
                f"typed parameter; {example}"
            )
        name = node.target.id
        kind = PARAMETER_TYPES.get(ast.unparse(node.annotation))
        if kind is None:
            raise NotebookError(
                f"{line}: parameter {name} has type "
                f"{ast.unparse(node.annotation)!r}; a parameter is one of "
                f"{', '.join(PARAMETER_TYPES)}"
            )
        try:
            default = ast.literal_eval(node.value)
        except ValueError:
            raise NotebookError(
                f"{line}: the default of {name} must be a literal, not `{ast.unparse(node.value)}`"
            ) from None
        if type(default) is not kind:
            article = "an" if kind is int else "a"
            raise NotebookError(
                f"{line}: the default of {name} is {default!r}, not {article} {kind.__name__}"
            )
        help_text = comments.get(node.end_lineno, "")
        if not help_text:
            raise NotebookError(f"{line}: parameter {name} has no help comment; {example}")
        if name in out:
            raise NotebookError(f"{line}: parameter {name} is declared twice")
        out[name] = Parameter(name, kind, default, help_text)
    return out


def notebook_parameters(path: str | Path) -> dict[str, Parameter]:
    """The parameters a stage notebook declares in its parameters cell, in order (with the run
    settings every stage notebook also declares)."""
    return parse_parameters(parameters_cell(path), f"{path}, parameters cell")
