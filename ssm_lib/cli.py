"""The ``ssm`` command line: a thin layer, each verb parses its arguments and calls the library."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _add_ingest_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--units",
        choices=["mm", "cm", "m"],
        default=None,
        help="units of the meshes (default: refuse sizes that look like m or cm)",
    )
    p.add_argument(
        "--keep-largest",
        action="store_true",
        help="keep the largest component of a mesh with several (with a warning)",
    )
    p.add_argument(
        "--distal-cut",
        default="auto",
        help="crop whole aortas: 'auto' (above the first abdominal branch), 'none', "
        "or a length in mm along the centerline from the root",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="parallel worker processes (default: one per core, at most one per mesh; 0 = in this process)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="write each opened mesh as <out>/<sample>.vtp with its ends in <sample>.ends.json",
    )


def _ingest_kwargs(args) -> dict:
    from ssm_lib.pipeline.steps.ingest import ingest_options

    return ingest_options(args.units or "", args.keep_largest, args.distal_cut)


def _report(done, failed, out: Path | None) -> int:
    from ssm_lib.io.mesh_files import write_mesh
    from ssm_lib.pipeline.steps.ingest import summary_table

    print(summary_table(done, failed))
    if out is not None:
        for sid, res in done.items():
            write_mesh(res.mesh, out / f"{sid}.vtp")
            (out / f"{sid}.ends.json").write_text(
                json.dumps(
                    {
                        "sample": sid,
                        "ends": [e.to_dict() for e in res.aorta.ends],
                        "notes": res.aorta.notes,
                    },
                    indent=1,
                    sort_keys=True,
                )
            )
        print(f"wrote {len(done)} opened meshes to {out}")
    return 0 if done else 1


def _registry(args):
    from ssm_lib.pipeline.registry import Registry

    return Registry(args.registry)


def _run_parameters(args) -> dict:
    from ssm_lib.pipeline.runner import parse_overrides, resolve_parameters

    overrides = parse_overrides(args.p or [], args.params)
    if getattr(args, "cohort", None):
        overrides.setdefault("cohort", {})["source"] = str(args.cohort.resolve())
    elif getattr(args, "synthetic", None) is not None:
        if args.synthetic < 1:
            raise ValueError(
                f"--synthetic {args.synthetic}: N must be at least 1 (at least 3 for a shape model)"
            )
        overrides.setdefault("cohort", {}).update(source="synthetic", n_synthetic=args.synthetic)
    return resolve_parameters(overrides)


def cmd_run(args) -> int:
    """Run the pipeline's stage notebooks (papermill), each into its registry entry, a stage as
    soon as the stages it reads are made (up to --parallel-stages at once, in the table's order);
    a stage whose entry exists (same parameters, inputs and code) is not run again. Each refused
    sample is named in one line with its reason; the run ends with what it made (per stage the
    samples in and refused, the model's first variances, the reports)."""
    import os

    from ssm_lib.pipeline.runner import run
    from ssm_lib.pipeline.summary import run_summary

    reg = _registry(args)
    done = run(
        _run_parameters(args),
        registry=reg,
        until=args.until,
        workers=args.workers,
        # a scheduler file is read by every stage's kernel, which runs in its entry's folder
        scheduler=(
            os.path.abspath(args.scheduler)
            if args.scheduler and os.path.isfile(args.scheduler)
            else args.scheduler or ""
        ),
        max_failures=args.max_failures,
        reports=args.reports,
        verbose=args.verbose,
        parallel_stages=args.parallel_stages,
    )
    print(run_summary(reg, done, args.reports))
    return 0


def cmd_status(args) -> int:
    """Say for each stage whether it is fresh or stale, and which parameter, input or code change
    made it stale."""
    from ssm_lib.pipeline.runner import status

    rows = status(_run_parameters(args), registry=_registry(args))
    for stage, state, why in rows:
        print(f"{stage:14s} {state:6s} {why}")
    return 0


def _stage_ref(text: str, reg) -> tuple[str, str]:
    """``STAGE/REF`` or a bare id (prefix) searched in every stage."""
    if "/" in text:
        stage, _, ref = text.partition("/")
        return stage, reg.resolve(stage, ref)
    hits = [(k.stage, k.id) for k in reg.list_entries() if k.id.startswith(text)]
    if len(hits) != 1:
        raise ValueError(f"{text!r} matches {len(hits)} entries; write STAGE/ID")
    return hits[0]


def cmd_registry(args) -> int:
    """Inspect and manage the registry."""
    from ssm_lib.io.canonical import canonical_json

    reg = _registry(args)
    if args.action == "list":
        refs = reg.refs()
        for key in reg.list_entries(args.stage):
            names = [n for n, i in refs.get(key.stage, {}).items() if i == key.id]
            try:
                meta = reg.entry(key.stage, key.id).meta
                info = (
                    f"{len(meta['samples'])} samples, {len(meta['failed'])} failed, "
                    f"{meta['end_time']}"
                )
            except Exception as exc:  # a corrupt entry is listed, not fatal
                info = f"unreadable: {exc}"
            print(f"{key.stage}/{key.id}  {info}  {' '.join(names)}")
    elif args.action == "show":
        stage, eid = _stage_ref(args.target, reg)
        print(canonical_json(reg.entry(stage, eid).meta, indent=1))
    elif args.action == "log":
        stage, eid = _stage_ref(args.target, reg)
        for k in reg.lineage(stage, eid):
            meta = reg.entry(k.stage, k.id).meta
            params = ", ".join(f"{a}={b!r}" for a, b in sorted(meta["parameters"].items()))
            print(
                f"{k.stage}/{k.id}  {meta['end_time']}  inputs {meta['inputs'] or '{}'}\n"
                f"    {params}"
            )
    elif args.action == "verify":
        problems = reg.verify()
        for prob in problems:
            print(prob)
        n = len(reg.list_entries())
        print(f"{n} entries checked, {len(problems)} problem(s)")
        if problems and args.repair:
            moved, refs = reg.repair(problems)
            for path in moved:
                print(f"moved aside: {path}")
            for ref in refs:
                print(f"removed ref {ref} (its entry is gone)")
            left = reg.verify()
            print(
                f"repaired: {len(moved)} entries moved to {reg.root / '.corrupt'} (the next "
                f"run recomputes them), {len(refs)} refs removed; {len(left)} problem(s) left"
            )
            return 1 if left else 0
        return 1 if problems else 0
    elif args.action == "tag":
        stage, eid = _stage_ref(args.target, reg)
        reg.set_ref(stage, args.name, eid)
        print(f"{stage}/{args.name} -> {eid}")
    elif args.action == "gc":
        plan = reg.gc(apply=args.yes)
        if args.list:
            for stage, eid, size in plan.entries:
                print(f"  {stage}/{eid}  {size / 1e6:.1f} MB")
            for stage, key, size in plan.parts:
                print(f"  part {stage}/{key}  {size / 1e6:.2f} MB")
        print(plan.summary())
        if not plan.applied and (plan.entries or plan.parts):
            print("nothing removed: run `ssm registry gc --yes` to remove them")
    elif args.action == "export":
        stage, eid = _stage_ref(args.target, reg)
        out = reg.export(stage, eid, args.file)
        print(f"wrote {stage}/{eid} with its lineage to {out}")
    return 0


def cmd_ingest(args) -> int:
    """Ingest mesh files or folders (no registry) and print what was found in each."""
    from ssm_lib.pipeline.steps.ingest import ingest_paths

    done, failed = ingest_paths(
        args.paths, workers=args.workers, progress=True, **_ingest_kwargs(args)
    )
    return _report(done, failed, args.out)


def cmd_project(args) -> int:
    """Place new aortas (meshes or segmentations) in a model: each runs through the model's own
    stages 00-08 with the model's parameters, and its score, z-score and percentile per mode,
    its Mahalanobis distance and its reconstruction error are printed and written to the
    registry (stage `project`, with a one-page report.html). Exit 1 when a mesh was refused."""
    import os

    from ssm_lib.pipeline.console import kernel_env
    from ssm_lib.pipeline.project import project_files
    from ssm_lib.pipeline.registry import Registry

    # the report's picture renders here: the render window a stage kernel gets (no X probing)
    for key, value in kernel_env(verbose=True).items():
        if key.startswith("VTK_"):
            os.environ.setdefault(key, value)
    ref = args.model.split("/", 1)[1] if args.model.startswith("pca/") else args.model
    done, failed = project_files(Registry(args.registry), args.paths, ref, args.modes)
    print(f"{len(done)} placed, {len(failed)} refused")
    return 1 if failed else 0


def cmd_synth(args) -> int:
    """Write the synthetic cohort (meshes with their ground truth) to a folder."""
    from ssm_lib import synthetic
    from ssm_lib.io.mesh_files import write_mesh

    params = synthetic.cohort_params(args.n, seed=args.seed, ends=args.ends)
    refused = 0
    for p, sid in zip(params, synthetic.sample_ids(args.n)):
        try:
            aorta = synthetic.make_aorta(p, sid)
        except ValueError as e:  # a draw whose geometry is impossible: the others still come
            refused += 1
            print(f"{sid}: refused: {e}; left out (another --seed draws other aortas)")
            continue
        write_mesh(aorta.to_polydata(), args.out / f"{sid}.vtp")
        (args.out / f"{sid}.truth.json").write_text(aorta.ground_truth_json())
        print(f"{sid}: {aorta.mesh.n_points} vertices, {p.variant}, {len(aorta.ostia)} ostia")
    print(f"{args.n - refused} of {args.n} aortas written to {args.out}, {refused} refused")
    return 0


def cmd_figures(args) -> int:
    """Regenerate the thesis's figures from the latest registry entries (PNG, HTML and an
    index page that says which entries each came from)."""
    from ssm_lib.pipeline.figures import figures_from_registry
    from ssm_lib.pipeline.registry import Registry

    records, index = figures_from_registry(Registry(args.registry), args.out)
    made = [r for r in records if not r.get("skipped")]
    for r in records:
        print(f"{r['id']:12s} {'skipped: ' + r['skipped'] if r.get('skipped') else r['title']}")
    print(f"{len(made)} figures in {args.out}; index: {index}")
    return 0 if made else 1


def _model_dataset(target: str, registry):
    """A model dataset from a netCDF file (an `ssm registry export`, a model.nc) or a
    registry target (pca/latest, an id)."""
    import xarray as xr

    from ssm_lib.pipeline.registry import Registry

    path = Path(target)
    if path.is_file():
        return xr.load_dataset(path, engine="netcdf4")
    reg = Registry(registry)
    stage, _, ref = target.partition("/") if "/" in target else ("pca", "", target)
    entry = reg.entry(stage, ref or "latest")
    ds = entry.open_dataset("data")
    ds.attrs["source_entry"] = f"{stage}/{entry.id}"
    return ds


def cmd_explore(args) -> int:
    """Serve the principal-component explorer (a trame app) for a shape model: sliders per mode
    in standard deviations, presets, a sample picker, and export of the shape (VTP, STL or PLY)
    into one folder. Open the printed address: it carries this launch's secret, and only that
    page (same origin) can drive the app."""
    from ssm_lib.viz.explore_app import host_warning, serve

    warning = host_warning(args.host)
    if warning:
        print(warning, file=sys.stderr)
    model = _model_dataset(args.model, args.registry)
    serve(
        model,
        args.host,
        args.port,
        n_modes=args.modes,
        export_dir=args.export_dir,
        on_ready=lambda url: print(
            f"ssm explore: open {url} (exports go into {args.export_dir}/; Ctrl-C stops)",
            flush=True,
        ),
    )
    return 0


def cmd_sample(args) -> int:
    """Draw whole aortas from a whole-aorta model (mode weights standard normal, truncated at
    --sd-limit) and write each as a CFD case folder: the capped surface with its face labels
    (surface.vtp, one STL per face), a volume mesh (mesh.vtu: tetrahedra, and boundary-layer
    prisms along the wall) and case.json with the boundary conditions. Implausible draws are rejected, counted and never written; draws go on
    until N cases are made (or 10 N draws)."""
    import json
    import os

    from ssm_lib.pipeline.steps.cases import sample_cases, summary_lines
    from ssm_lib.shape.model import ShapeModel

    model_ds = _model_dataset(args.model, args.registry)
    model = ShapeModel.from_dataset(model_ds)
    out = Path(args.out)
    if out.exists() and any(out.glob("case_*")):
        raise ValueError(f"{out} already holds cases: give an empty or new --out folder")

    def write(summary):  # sample.json after every batch of draws, replaced atomically
        record = {k: v for k, v in summary.items() if k != "accepted"}
        record["cases"] = {
            name: {"draw": c["draw"], "seed": c["seed"], "weights_sd": c["weights_sd"]}
            for name, c in summary["accepted"].items()
        }
        tmp = out / ".sample.json.partial"
        tmp.write_text(json.dumps(record, indent=2) + "\n")
        os.replace(tmp, out / "sample.json")

    summary = sample_cases(
        model,
        model_ds,
        args.n,
        out,
        seed=args.seed,
        modes=args.modes,
        sd_limit=args.sd_limit,
        edge_size=args.edge_size,
        extension=args.extension,
        layers=args.layers,
        first_layer=args.first_layer,
        bc={"inlet_flow_l_min": args.inlet_flow},
        model_id=str(model_ds.attrs.get("source_entry", args.model)),
        workers=args.workers,
        on_round=write,
    )
    for line in summary_lines(summary):
        print(line)
    print(f"cases in {out}/ (sample.json lists the draws, their weights and the rejections)")
    return 0 if len(summary["accepted"]) == args.n else 1


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ssm",
        description="Statistical shape models of the thoracic aorta with its head "
        "vessels (GSDF). Each verb has its own --help.",
    )
    sub = parser.add_subparsers(dest="verb", required=True, metavar="VERB")

    def registry_option(p):
        p.add_argument(
            "--registry",
            type=Path,
            default=None,
            help="registry folder (default: $SSM_REGISTRY or ./registry)",
        )

    def model_argument(p):
        p.add_argument(
            "model",
            nargs="?",
            default="pca/latest",
            help="a model netCDF file, or a registry target (default pca/latest)",
        )

    def parameter_options(p):
        src = p.add_mutually_exclusive_group()
        src.add_argument("--cohort", type=Path, help="a folder of meshes (VTP, VTK, STL, PLY, OBJ)")
        src.add_argument(
            "--synthetic",
            type=int,
            default=None,
            metavar="N",
            help="the synthetic cohort of N aortas (the default cohort: 24)",
        )
        p.add_argument("--params", type=Path, help="YAML file {stage: {name: value}}")
        p.add_argument(
            "-p",
            action="append",
            metavar="STAGE.NAME=VALUE",
            help="set one stage parameter (repeatable), e.g. -p cohort.seed=3",
        )
        registry_option(p)

    p = sub.add_parser(
        "run",
        help="run the pipeline (default: on the synthetic cohort)",
        description=cmd_run.__doc__,
    )
    parameter_options(p)
    p.add_argument("--until", help="stop after this stage")
    p.add_argument(
        "--workers",
        type=int,
        default=2,
        help="local dask workers for per-sample work (0 = in-process)",
    )
    p.add_argument(
        "--scheduler",
        help="an existing dask scheduler: its address (tcp://HOST:PORT) or the file `dask "
        "scheduler --scheduler-file FILE` wrote (a path every worker shares)",
    )
    p.add_argument(
        "--max-failures",
        type=int,
        default=-1,
        metavar="K",
        help="stop when more than K samples fail (default: no limit)",
    )
    p.add_argument(
        "--parallel-stages",
        type=int,
        default=2,
        metavar="N",
        help="run up to N stages at once when their inputs are made (default 2; 1: one after "
        "the other); they share the dask workers",
    )
    p.add_argument(
        "--reports",
        type=Path,
        default=Path("reports"),
        help="where HTML copies of the executed notebooks go (default reports/)",
    )
    p.add_argument(
        "-v",
        "--verbose",
        action="store_true",
        help="show everything the notebooks' kernels and dask print (library "
        "warnings, dask's logs of failed tasks), not only progress and errors",
    )
    p.set_defaults(func=cmd_run)

    p = sub.add_parser(
        "status", help="which stages are fresh or stale, and why", description=cmd_status.__doc__
    )
    parameter_options(p)
    p.set_defaults(func=cmd_status)

    p = sub.add_parser(
        "registry",
        help="list, show, log, verify, gc, tag, export entries",
        description=cmd_registry.__doc__,
    )
    rsub = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    q = rsub.add_parser("list", help="every entry with its samples and names")
    q.add_argument("stage", nargs="?", help="only this stage")
    registry_option(q)
    for action, helptext in [
        ("show", "an entry's meta.json"),
        ("log", "an entry's lineage back to the cohort"),
    ]:
        q = rsub.add_parser(action, help=helptext)
        q.add_argument("target", help="STAGE/ID, STAGE/NAME or an id (prefix)")
        registry_option(q)
    q = rsub.add_parser("verify", help="re-hash every file; exit 1 on any change")
    q.add_argument(
        "--repair",
        action="store_true",
        help="move corrupt entries aside (to .corrupt/) so the next run recomputes them",
    )
    registry_option(q)
    q = rsub.add_parser(
        "gc",
        help="remove what no ref reaches (a dry run without --yes)",
        description="List, and with --yes remove, the entries outside the lineage of every "
        "ref (latest and tags) and the stored sample parts no kept entry lists.",
    )
    q.add_argument("--yes", action="store_true", help="remove them (default: only list)")
    q.add_argument("--list", action="store_true", help="name every entry and part it removes")
    registry_option(q)
    q = rsub.add_parser("tag", help="name an entry: refs/<stage>/NAME")
    q.add_argument("name")
    q.add_argument("target", help="STAGE/ID or an id (prefix)")
    registry_option(q)
    q = rsub.add_parser("export", help="one self-describing netCDF file with the lineage")
    q.add_argument("target", help="STAGE/ID, STAGE/NAME or an id (prefix)")
    q.add_argument("file", type=Path)
    registry_option(q)
    p.set_defaults(func=cmd_registry)

    p = sub.add_parser(
        "ingest", help="validate and open meshes, name their ends", description=cmd_ingest.__doc__
    )
    p.add_argument("paths", nargs="+", type=Path, help="mesh files or folders of meshes")
    _add_ingest_options(p)
    p.set_defaults(func=cmd_ingest)

    p = sub.add_parser(
        "project", help="place new aortas in a model", description=cmd_project.__doc__
    )
    p.add_argument("paths", nargs="+", type=Path, help="mesh files or label maps")
    p.add_argument("--model", default="pca/latest", help="the model: pca/ID or pca/NAME")
    p.add_argument(
        "--modes",
        type=int,
        default=None,
        help="modes in the Mahalanobis distance (default: those explaining 90%% of the variance)",
    )
    registry_option(p)
    p.set_defaults(func=cmd_project)

    p = sub.add_parser(
        "figures", help="the thesis's figures from the registry", description=cmd_figures.__doc__
    )
    registry_option(p)
    p.add_argument(
        "--out",
        type=Path,
        default=Path("reports") / "figures",
        help="output folder (default reports/figures)",
    )
    p.set_defaults(func=cmd_figures)

    # no abbreviations: the old `--export FILE` must fail, not become --export-dir FILE
    p = sub.add_parser(
        "explore",
        help="serve the interactive PC explorer (trame)",
        description=cmd_explore.__doc__,
        allow_abbrev=False,
    )
    model_argument(p)
    registry_option(p)
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to listen on (default 127.0.0.1; 0.0.0.0 for every interface, "
        "with a warning: the app has no authentication)",
    )
    p.add_argument("--port", type=int, default=8080, help="port (default 8080; 0: any free)")
    p.add_argument("--modes", type=int, default=5, help="modes with a slider (default 5)")
    p.add_argument(
        "--export-dir",
        type=Path,
        default=Path("reports") / "exports",
        help="the only folder 'export VTP' writes into; the page takes a bare file "
        "name and never overwrites (default reports/exports)",
    )
    p.set_defaults(func=cmd_explore)

    p = sub.add_parser(
        "sample",
        help="draw whole aortas from a model and write each as a CFD case",
        description=cmd_sample.__doc__,
        allow_abbrev=False,
    )
    model_argument(p)
    registry_option(p)
    p.add_argument("--n", type=int, default=20, help="cases to make (default 20)")
    p.add_argument("--seed", type=int, default=0, help="seed of the draws (default 0)")
    p.add_argument("--modes", type=int, default=0, help="modes drawn (default 0: all)")
    p.add_argument(
        "--sd-limit", type=float, default=3.0, help="truncation of each weight, in sd (default 3)"
    )
    p.add_argument(
        "--edge-size", type=float, default=1.0, help="volume mesh edge size, mm (default 1.0)"
    )
    p.add_argument(
        "--extension", type=float, default=0.0, help="flow extensions, in radii (default 0)"
    )
    p.add_argument(
        "--layers",
        type=int,
        default=3,
        help="boundary-layer prisms along the wall (default 3; 0: tetrahedra only)",
    )
    p.add_argument(
        "--first-layer",
        type=float,
        default=0.0,
        help="the first layer's height, mm (default 0: a tenth of --edge-size; growth 1.2)",
    )
    p.add_argument(
        "--inlet-flow", type=float, default=5.0, help="steady inlet flow, L/min (default 5)"
    )
    p.add_argument("--workers", type=int, default=2, help="dask workers (default 2; 0: serial)")
    p.add_argument("--out", type=Path, required=True, help="the folder of the case folders")
    p.set_defaults(func=cmd_sample)

    p = sub.add_parser(
        "synth",
        help="write the synthetic cohort with its ground truth",
        description=cmd_synth.__doc__,
    )
    p.add_argument("--n", type=int, default=24, help="number of aortas (default 24)")
    p.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    p.add_argument("--ends", choices=["open", "closed"], default="open")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.set_defaults(func=cmd_synth)
    return parser


def main(argv: list[str] | None = None) -> int:
    from ssm_lib.pipeline.registry import RegistryError

    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (OSError, ValueError, RuntimeError, RegistryError) as exc:
        print(f"ssm {args.verb}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:  # Ctrl-C: one line (what was running says why), as a shell
        print(f"ssm {args.verb}: interrupted" + (f" {exc}" if str(exc) else ""), file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
