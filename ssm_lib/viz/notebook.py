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
    """Display the PNG at ``path`` in the notebook (``width`` px, default its own). A picture
    wider than ``width`` is embedded at that width, not at its own: the executed notebook keeps
    what it shows, and the full picture stays in its file (stage 13's notebook: 7.4 MB of
    pictures shown at 700 px -> about a fifth). Returns nothing, so the run's temporary path
    never lands in the executed notebook as an output."""
    from IPython.display import Image

    data = _downscaled_png(Path(path), width) if width else None
    if data is None:
        show(Image(filename=str(path), width=width))
    else:
        show(Image(data=data, format="png", width=width))


def show_linked_image(
    relative: str | Path, width: int | None = None, show: Callable[[object], None] = _display
) -> None:
    """Display a picture by reference: the executed notebook keeps ``<img src="relative">``,
    not the picture. For pictures that stay beside the notebook as files of the same entry, and
    beside its report (stage 13's figures: ``figures/`` in the entry and ``reports/figures/``
    beside ``reports/13_figures.html``); embedded, its 34 previews were 3.5 MB of the demo's
    registry and as much of its reports. ``relative`` must be relative and stay below the
    notebook's folder."""
    from html import escape

    from IPython.display import HTML

    rel = Path(relative)
    if rel.is_absolute() or ".." in rel.parts:
        raise ValueError(f"{relative}: a linked picture must be a path below the notebook's folder")
    size = f' width="{int(width)}"' if width else ""
    show(HTML(f'<img src="{escape(rel.as_posix())}"{size} alt="{escape(rel.name)}">'))


def _downscaled_png(path: Path, width: int) -> bytes | None:
    """The PNG at ``path`` resampled to ``width`` px wide (PNG bytes), or None when it is not
    wider than that."""
    import io

    from PIL import Image as PILImage

    with PILImage.open(path) as img:
        if img.width <= width:
            return None
        height = max(1, round(img.height * width / img.width))
        small = img.convert("RGBA" if "A" in img.getbands() else "RGB").resize(
            (width, height), PILImage.Resampling.LANCZOS
        )
    buf = io.BytesIO()
    small.save(buf, format="png", optimize=True)
    return buf.getvalue()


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
