"""What a stage notebook shows inline: figures it writes into its output folder, pictures, and
the table of samples that failed."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path


def _display(obj) -> None:
    from IPython.display import display

    display(obj)


def show_image(
    path: str | Path, width: int | None = None, show: Callable[[object], None] = _display
) -> None:
    """Display the PNG at ``path`` in the notebook (``width`` px, default its own). Returns
    nothing, so the run's temporary path never lands in the executed notebook as an output."""
    from IPython.display import Image

    show(Image(filename=str(path), width=width))


def show_failures(failed: Mapping[str, str]):
    """The samples that failed with their errors, as a table (``None`` and a line saying so
    when none did)."""
    import pandas as pd

    if not failed:
        print("no sample failed")
        return None
    return pd.DataFrame({"error": dict(failed)}).rename_axis("sample")


def sample_table(rows: list[dict], index: str = "sample"):
    """A table of per-sample rows indexed by ``index``; a note when no sample was computed in
    this run (every one was reused from the part store)."""
    import pandas as pd

    if not rows:
        return "no sample computed in this run: every sample's result was reused"
    return pd.DataFrame(rows).set_index(index)
