"""What a stage notebook shows inline: figures it writes into its output folder, pictures, and
the table of samples that failed."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path


def _display(obj) -> None:
    from IPython.display import display

    display(obj)


#: the widest preview a stage notebook embeds (px): about the width a notebook shows
PREVIEW_WIDTH = 900
#: the colours of an embedded preview (an adaptive palette, dithered)
PREVIEW_COLOURS = 256


def show_image(
    path: str | Path,
    width: int | None = PREVIEW_WIDTH,
    show: Callable[[object], None] = _display,
) -> None:
    """Display the PNG at ``path`` in the notebook as a preview: at most ``width`` px wide
    (None: its own width) and in :data:`PREVIEW_COLOURS` colours. The executed notebook keeps
    what it shows and the file itself is untouched; the thesis's figures are written in full by
    stage 13. On the 24-aorta demo the stage notebooks' 30 pictures (up to 1,800 px wide, full
    colour) were 4.9 MB, 6.6 MB in the notebooks' base64; as previews, 1.4 MB. Returns
    nothing, so the run's temporary path never lands in the executed notebook as an output."""
    from IPython.display import Image

    show(Image(data=_preview_png(Path(path), width), format="png"))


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


def _preview_png(path: Path, width: int | None) -> bytes:
    """The PNG at ``path`` over white, resampled to ``width`` px wide when it is wider, in an
    adaptive palette of :data:`PREVIEW_COLOURS` colours (PNG bytes)."""
    import io

    from PIL import Image as PILImage

    with PILImage.open(path) as img:
        rgba = img.convert("RGBA")
    flat = PILImage.new("RGB", rgba.size, "white")
    flat.paste(rgba, mask=rgba.getchannel("A"))
    if width and flat.width > width:
        height = max(1, round(flat.height * width / flat.width))
        flat = flat.resize((int(width), height), PILImage.Resampling.LANCZOS)
    buf = io.BytesIO()
    flat.quantize(PREVIEW_COLOURS).save(buf, format="png", optimize=True)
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
