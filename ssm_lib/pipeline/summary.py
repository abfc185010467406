"""The end of a run: what it made, read back from the registry entries of the stages it went
through (so a run with nothing to do reports what is there, like one that ran)."""

from __future__ import annotations

from pathlib import Path

from ssm_lib.pipeline.stages import STAGES, Stage

#: how many principal components the summary quotes
SUMMARY_MODES = 3


def run_summary(
    registry,
    done: list[tuple[str, str, str]],
    reports: Path | None,
    stages: dict[str, Stage] = STAGES,
) -> str:
    """Plain text: per stage of ``done`` ((stage, id, "ran" | "fresh"), as :func:`run` returns
    it) its entry, the samples in it and those it refused, and its report when present; the
    share of the variance of the first principal components when the pca stage is among them;
    the figures' index and the explorer when present."""
    if not done:
        return "nothing to summarize: no stage was planned"
    lines = [f"{'stage':13s} {'run':5s}  {'entry':16s}  {'samples':>7s}  {'refused':>7s}  report"]
    for name, eid, state in done:
        entry = registry.entry(name, eid)
        html = reports / f"{stages[name].path.stem}.html" if reports is not None else None
        shown = str(html) if html is not None and html.is_file() else "-"
        lines.append(
            f"{name:13s} {state:5s}  {eid:16s}  {len(entry.samples):7d}  "
            f"{len(entry.failed):7d}  {shown}"
        )
    pca_id = next((eid for name, eid, _ in done if name == "pca"), None)
    if pca_id is not None:
        lines.append(variance_line(registry.entry("pca", pca_id).open_dataset("data")))
    for what, rel in (("figures", Path("figures") / "index.html"), ("explorer", "explorer.html")):
        if reports is not None and (reports / rel).is_file():
            lines.append(f"{what}: {reports / rel}")
    return "\n".join(lines)


def variance_line(model) -> str:
    """``model: PC1 70.1 %, PC2 15.0 %, PC3 7.0 % of the variance (92.1 % together)`` from a
    model dataset's ``explained_variance_ratio(mode)``."""
    ratio = [float(r) for r in model["explained_variance_ratio"].values[:SUMMARY_MODES]]
    parts = ", ".join(f"PC{i + 1} {100 * r:.1f} %" for i, r in enumerate(ratio))
    return (
        f"model: {parts} of the variance ({100 * sum(ratio):.1f} % together, "
        f"{model.sizes['mode']} modes)"
    )
