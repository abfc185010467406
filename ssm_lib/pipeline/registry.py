"""The data-versioned registry: immutable, content-addressed stage entries on disk.

Layout of a registry folder (``registry/`` of the current directory by default, ``SSM_REGISTRY``
or an explicit path)::

    <root>/<stage>/<id>/        an entry: data.nc (and other .nc), meta.json, executed notebook
    <root>/refs/<stage>/<name>  a text file holding an id (e.g. ``latest``)
    <root>/.tmp/<token>/        an entry being written; <token>.lock is flock-ed by its writer
    <root>/.lock                flock-ed while the registry is modified; holds the holder's pid

An entry id is the shortened sha256 of the canonical JSON of {stage, parameters, inputs,
code_hash} (:func:`ssm_lib.pipeline.hashing.entry_id`, where the code hashes are made). Entries
are written into a temporary folder and renamed into place atomically; an existing entry is
never overwritten. Only JSON and netCDF are ever read back.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import fcntl
import hashlib
import importlib.metadata
import json
import os
import platform
import re
import secrets
import shutil
import threading
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from ssm_lib.io.canonical import canonical_json
from ssm_lib.pipeline.hashing import ID_LENGTH, entry_id

__all__ = [
    "SCHEMA_VERSION",
    "ID_LENGTH",
    "PACKAGES",
    "RegistryError",
    "EntryExistsError",
    "CorruptEntryError",
    "canonical_json",
    "default_root",
    "Registry",
    "Entry",
    "EntryKey",
    "Writer",
    "Problem",
]

SCHEMA_VERSION = 1
#: distributions whose versions go into meta.json (missing -> null)
PACKAGES = (
    "numpy",
    "xarray",
    "netCDF4",
    "pyvista",
    "vtk",
    "scipy",
    "scikit-learn",
    "papermill",
    "ssm_lib",
)
META = "meta.json"
_STAGE_RE = re.compile(r"^[a-z][a-z0-9_]*$")
_ID_RE = re.compile(r"^[0-9a-f]{%d}$" % ID_LENGTH)
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
_RESERVED_STAGES = {"refs", "samples"}
_compute_id = entry_id  # Registry.writer's argument is also called entry_id

# Lock depth per (registry root, thread) held by this process, so nested ``Registry.lock()``
# calls (e.g. a runner holding the lock while a writer commits) do not deadlock on flock, whose
# locks belong to open file descriptions, not processes.
_HELD: dict[tuple[str, int], list] = {}


class RegistryError(Exception):
    """A registry operation failed; the message says which entry and what to do."""


class NoSamplesDatasetError(RegistryError):
    """None of the samples asked for has the dataset (e.g. no ground truth): a cohort's real
    meshes beside synthetic ones."""


class EntryExistsError(RegistryError):
    """The entry being written exists already (entries are never overwritten)."""


class CorruptEntryError(RegistryError):
    """An entry's files do not match the sha256 and sizes its meta.json recorded (or it has no
    readable meta.json): it must not be reused or read."""

    def __init__(self, stage: str, id: str, file: str, why: str = ""):
        self.stage, self.id, self.file, self.why = stage, id, file, why
        super().__init__(
            f"[{stage}] entry {id} is corrupt ({file}{': ' + why if why else ''}): "
            "delete it or run ssm registry verify --repair"
        )

    def __reduce__(self):
        return (type(self), (self.stage, self.id, self.file, self.why))


#: Files already checked in this process: path -> (size, mtime_ns, inode, sha256), so a file
#: read many times (an input opened by several cells) is hashed once while it is unchanged.
_CHECKED: dict[str, tuple[int, int, int, str]] = {}


def check_file(stage: str, id: str, folder: Path, rel: str, record: Mapping[str, Any]) -> None:
    """Check one file of an entry against its meta.json record (size first, then sha256);
    raise :class:`CorruptEntryError` naming it on any difference."""
    path = folder / rel
    try:
        st = path.stat()
    except OSError:
        raise CorruptEntryError(stage, id, rel, "missing") from None
    if st.st_size != record.get("size"):
        raise CorruptEntryError(
            stage, id, rel, f"{st.st_size} bytes, {record.get('size')} recorded"
        )
    key = (st.st_size, st.st_mtime_ns, st.st_ino)
    seen = _CHECKED.get(str(path))
    if seen is not None and seen[:3] == key and seen[3] == record.get("sha256"):
        return
    digest, _ = _sha256_file(path)
    if digest != record.get("sha256"):
        raise CorruptEntryError(stage, id, rel, "sha256 differs from meta.json")
    _CHECKED[str(path)] = (*key, digest)


def package_versions() -> dict[str, str | None]:
    """Versions of :data:`PACKAGES` (and python) from importlib.metadata; missing -> None."""
    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in PACKAGES:
        candidates = (name, "aorta-ssm") if name == "ssm_lib" else (name,)
        out[name] = None
        for cand in candidates:
            try:
                out[name] = importlib.metadata.version(cand)
                break
            except importlib.metadata.PackageNotFoundError:
                continue
    return out


def default_root() -> Path:
    """``$SSM_REGISTRY`` if set, else ``./registry``."""
    return Path(os.environ.get("SSM_REGISTRY") or "registry")


def _utcnow() -> str:
    return _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def _sha256_file(path: Path) -> tuple[str, int]:
    h = hashlib.sha256()
    size = 0
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
            size += len(chunk)
    return h.hexdigest(), size


def _fsync_path(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _list_files(folder: Path) -> list[str]:
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file())


def _check_stage(stage: str) -> str:
    if not isinstance(stage, str) or not _STAGE_RE.match(stage) or stage in _RESERVED_STAGES:
        raise RegistryError(
            f"invalid stage name {stage!r}: use lower-case letters, digits and "
            "'_' starting with a letter (not 'refs')"
        )
    return stage


def _check_name(name: str, what: str) -> str:
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise RegistryError(
            f"invalid {what} {name!r}: use letters, digits, '.', '_' and '-' "
            "(no '/' and not starting with '.')"
        )
    return name


# --------------------------------------------------------------------------- entries
class EntryKey(NamedTuple):
    """(stage, id) of an entry."""

    stage: str
    id: str


@dataclass(frozen=True)
class Problem:
    """One inconsistency found by :meth:`Registry.verify`."""

    entry: str  # entry folder path
    file: str | None  # file name within the entry, None for the entry as a whole
    message: str
    expected: Any = None
    actual: Any = None

    def __str__(self) -> str:
        where = self.entry if self.file is None else f"{self.entry}/{self.file}"
        extra = (
            ""
            if self.expected is None and self.actual is None
            else (f" (expected {self.expected}, found {self.actual})")
        )
        return f"{where}: {self.message}{extra}"


@dataclass(frozen=True)
class Entry:
    """A committed registry entry (read-only view)."""

    stage: str
    id: str
    path: Path
    meta: dict[str, Any] = field(repr=False)

    @property
    def key(self) -> EntryKey:
        return EntryKey(self.stage, self.id)

    @property
    def inputs(self) -> dict[str, str]:
        return dict(self.meta.get("inputs", {}))

    @property
    def parameters(self) -> dict[str, Any]:
        return dict(self.meta.get("parameters", {}))

    @property
    def samples(self) -> list[str]:
        return list(self.meta.get("samples", []))

    @property
    def failed(self) -> dict[str, str]:
        return dict(self.meta.get("failed", {}))

    @property
    def files(self) -> dict[str, dict[str, Any]]:
        return dict(self.meta.get("files", {}))

    def datasets(self) -> list[str]:
        """Names of the entry's netCDF datasets: its ``<name>.nc`` files, and for a per-sample
        stage the datasets its parts hold (:mod:`ssm_lib.pipeline.parts`)."""
        own = {f[:-3] for f in self.files if f.endswith(".nc") and "/" not in f}
        return sorted(own | set(self.part_index().get("datasets", [])))

    @property
    def has_parts(self) -> bool:
        """Whether the entry is a per-sample stage's index of parts (``parts.json``)."""
        from ssm_lib.pipeline.parts import PARTS_FILE

        return PARTS_FILE in self.files

    def part_index(self) -> dict:
        """The checked ``parts.json`` ({"datasets", "parts": {sample: {key, sha256}}}), or {}."""
        from ssm_lib.pipeline.parts import PARTS_FILE, read_index

        if not self.has_parts:
            return {}
        self.check([PARTS_FILE])
        try:
            return read_index(self.path)
        except (OSError, ValueError) as e:
            raise CorruptEntryError(self.stage, self.id, PARTS_FILE, str(e)) from None

    def part_keys(self) -> dict[str, str]:
        """{sample: part key} of a per-sample entry ({} for others)."""
        return {s: r["key"] for s, r in self.part_index().get("parts", {}).items()}

    def check_parts(self) -> None:
        """Check every part the entry lists (its part.json and files); raise
        :class:`CorruptEntryError` naming the first that differs."""
        from ssm_lib.pipeline.parts import CorruptPartError, PartStore

        store = PartStore(self.path.parent.parent)
        for sample, rec in self.part_index().get("parts", {}).items():
            try:
                store.check(self.stage, rec["key"], rec["sha256"])
            except CorruptPartError as e:
                raise CorruptEntryError(
                    self.stage, self.id, f"the part of {sample}", str(e)
                ) from None

    def check(self, names: list[str] | None = None) -> None:
        """Check the entry's files (or only ``names``) against the sizes and sha256 in its
        meta.json; raise :class:`CorruptEntryError` naming the first that differs."""
        files = self.files
        for rel in sorted(files) if names is None else names:
            if rel not in files:
                raise CorruptEntryError(self.stage, self.id, rel, "not listed in meta.json")
            check_file(self.stage, self.id, self.path, rel, files[rel])

    def open_dataset(self, name: str = "data", samples=None):
        """Load ``<name>.nc`` fully into memory (engine netcdf4) and close the file. For a
        per-sample stage, the dataset assembled from its samples' parts (only ``samples``, in
        that order, when given: nothing else is read)."""
        import xarray as xr

        from ssm_lib.pipeline.parts import as_read

        path = self.path / f"{name}.nc"
        if f"{name}.nc" not in self.files and self.has_parts:
            return self._assembled(name, samples)
        if f"{name}.nc" not in self.files and not path.is_file():
            raise RegistryError(
                f"entry {self.stage}/{self.id} has no dataset {name!r} "
                f"(it has {self.datasets()}); pass one of those names"
            )
        self.check([f"{name}.nc"])  # hash on read: a changed byte is never read as data
        try:
            with xr.open_dataset(path, engine="netcdf4") as ds:
                return as_read(ds.load())
        except Exception as e:  # netCDF4 raises OSError/RuntimeError/ValueError on bad files
            raise RegistryError(
                f"cannot read {path} of entry {self.stage}/{self.id}: {e}; the file is corrupt: "
                "run `ssm registry verify`, then delete the entry folder and rerun the stage"
            ) from e

    def open_lazy(self, name: str = "data"):
        """``<name>.nc`` opened but not loaded: each variable is read when it is used, and a
        slice of it reads only that slice (one sample of a cohort array, as its per-sample
        chunks let). Checked against meta.json first, as :meth:`open_dataset` does; close it
        when done. An entry of per-sample parts is assembled into memory instead."""
        import xarray as xr

        from ssm_lib.pipeline.parts import as_read

        if f"{name}.nc" not in self.files:
            return self.open_dataset(name)  # parts, or the error naming the datasets it has
        self.check([f"{name}.nc"])
        path = self.path / f"{name}.nc"
        try:
            return as_read(xr.open_dataset(path, engine="netcdf4"))
        except Exception as e:  # netCDF4 raises OSError/RuntimeError/ValueError on bad files
            raise RegistryError(
                f"cannot read {path} of entry {self.stage}/{self.id}: {e}; the file is corrupt: "
                "run `ssm registry verify`, then delete the entry folder and rerun the stage"
            ) from e

    def _assembled(self, name: str, samples=None):
        from ssm_lib.pipeline.parts import CorruptPartError, PartStore, assemble

        index = self.part_index()
        if name not in index.get("datasets", []):
            raise RegistryError(
                f"entry {self.stage}/{self.id} has no dataset {name!r} "
                f"(it has {self.datasets()}); pass one of those names"
            )
        try:
            ds = assemble(PartStore(self.path.parent.parent), self.stage, index, name, samples)
        except CorruptPartError as e:
            raise CorruptEntryError(self.stage, self.id, f"a part of {name}", str(e)) from None
        except KeyError as e:
            raise RegistryError(f"entry {self.stage}/{self.id}: {e.args[0]}") from None
        except Exception as e:  # netCDF4 raises OSError/RuntimeError/ValueError on bad files
            raise RegistryError(
                f"cannot read dataset {name!r} of entry {self.stage}/{self.id} from its parts: "
                f"{e}; run `ssm registry verify --repair` and rerun the stage"
            ) from e
        if ds is None:
            raise NoSamplesDatasetError(
                f"entry {self.stage}/{self.id}: none of the samples asked for has dataset {name!r}"
            )
        return ds


class Writer:
    """Handle given by :meth:`Registry.writer`; write the entry's files into :attr:`path`.

    Set :attr:`samples` (list of sample ids in the entry) and :attr:`failed` ({sample: error
    message}). After the ``with`` block, :attr:`entry` is the committed entry and :attr:`reused`
    tells whether an identical entry committed concurrently by another run was kept instead.
    ``code``, if given, is what the code hash covers (per module), kept in meta.json under
    ``code`` (not part of the id).
    """

    def __init__(
        self,
        registry: Registry,
        stage: str,
        entry_id: str,
        path: Path,
        parameters: dict,
        inputs: dict,
        code_hash: str,
        code: Mapping[str, Any] | None = None,
    ) -> None:
        self.registry = registry
        self.stage = stage
        self.id = entry_id
        self.path = path
        self.parameters = parameters
        self.inputs = inputs
        self.code_hash = code_hash
        self.code = None if code is None else json.loads(canonical_json(dict(code)))
        self.samples: list[str] | None = None
        self.failed: dict[str, str] = {}
        self.computed: list[str] | None = None  # per-sample stages: the samples computed now
        self.start_time = _utcnow()
        self.end_time: str | None = None
        self.entry: Entry | None = None
        self.reused = False

    def _target(self, name: str) -> Path:
        parts = Path(name).parts
        if not parts or Path(name).is_absolute() or ".." in parts or name == META:
            raise RegistryError(
                f"invalid file name {name!r} in entry {self.stage}/{self.id}: "
                f"use a relative path inside the entry, not {META!r}"
            )
        target = self.path / name
        target.parent.mkdir(parents=True, exist_ok=True)
        return target

    def write_dataset(self, name: str, ds) -> Path:
        """Write ``ds`` to ``<name>.nc`` (engine netcdf4). The ``data`` dataset's ``sample``
        coordinate fills :attr:`samples` if they were not set."""
        _check_name(name, "dataset name")
        target = self._target(f"{name}.nc")
        ds.to_netcdf(target, engine="netcdf4")
        if name == "data" and self.samples is None and "sample" in ds.coords:
            self.samples = [str(s) for s in ds["sample"].values]
        return target

    def add_file(self, src: str | os.PathLike, name: str | None = None) -> Path:
        """Copy ``src`` (e.g. the executed notebook) into the entry as ``name``
        (default: its own name)."""
        src = Path(src)
        target = self._target(name or src.name)
        shutil.copyfile(src, target)
        return target

    def meta(self) -> dict[str, Any]:
        """meta.json content for the files currently in :attr:`path`."""
        files = {}
        for rel in _list_files(self.path):
            if rel == META:
                continue
            digest, size = _sha256_file(self.path / rel)
            files[rel] = {"sha256": digest, "size": size}
        meta = {
            "schema_version": SCHEMA_VERSION,
            "stage": self.stage,
            "id": self.id,
            "parameters": self.parameters,
            "inputs": self.inputs,
            "code_hash": self.code_hash,
            "packages": package_versions(),
            "start_time": self.start_time,
            "end_time": self.end_time or _utcnow(),
            "files": files,
            "samples": [str(s) for s in (self.samples or [])],
            "failed": {str(k): str(v) for k, v in self.failed.items()},
        }
        if self.code is not None:
            meta["code"] = self.code
        if self.computed is not None:
            meta["computed"] = [str(s) for s in self.computed]
        return meta


def _meta_text(meta: Mapping[str, Any]) -> str:
    return canonical_json(meta, indent=1) + "\n"


def _folder_size(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


@dataclass
class GcPlan:
    """What :meth:`Registry.gc` found (and removed, when ``applied``): (stage, id or part
    key, bytes) of the unreachable entries and parts, and of those kept."""

    entries: list = field(default_factory=list)
    parts: list = field(default_factory=list)
    kept: list = field(default_factory=list)
    parts_kept: list = field(default_factory=list)
    applied: bool = False

    def summary(self) -> str:
        def mb(rows):
            return sum(r[2] for r in rows) / 1e6

        verb = "removed" if self.applied else "would remove"
        return (
            f"{verb} {len(self.entries)} entries ({mb(self.entries):.1f} MB) and "
            f"{len(self.parts)} sample parts ({mb(self.parts):.1f} MB); kept "
            f"{len(self.kept)} entries ({mb(self.kept):.1f} MB) and {len(self.parts_kept)} "
            f"parts ({mb(self.parts_kept):.1f} MB) that a ref reaches"
        )


# --------------------------------------------------------------------------- registry
class Registry:
    """A registry folder. The constructor only stores the path; methods do the work.

    Parameters
    ----------
    root : path, optional
        Default: ``$SSM_REGISTRY`` or ``./registry`` (made absolute at construction).
    lock_timeout : float
        Seconds to wait for ``<root>/.lock`` before raising :class:`RegistryError`.
    """

    def __init__(self, root: str | os.PathLike | None = None, *, lock_timeout: float = 120.0):
        self.root = Path(os.path.abspath(root if root is not None else default_root()))
        self.lock_timeout = lock_timeout

    def __repr__(self) -> str:
        return f"Registry({str(self.root)!r})"

    # ---- paths
    def entry_path(self, stage: str, id: str) -> Path:
        return self.root / _check_stage(stage) / id

    @property
    def _tmp(self) -> Path:
        return self.root / ".tmp"

    def _ref_path(self, stage: str, name: str) -> Path:
        return self.root / "refs" / _check_stage(stage) / _check_name(name, "ref name")

    # ---- lock
    @contextlib.contextmanager
    def lock(self, timeout: float | None = None) -> Iterator[None]:
        """Hold ``<root>/.lock`` (fcntl.flock, exclusive); reentrant within a process.

        Raises :class:`RegistryError` naming the holder's pid after ``timeout`` seconds.
        """
        timeout = self.lock_timeout if timeout is None else timeout
        key = (str(self.root), threading.get_ident())
        held = _HELD.get(key)
        if held is not None:
            held[1] += 1
            try:
                yield
            finally:
                held[1] -= 1
            return
        self.root.mkdir(parents=True, exist_ok=True)
        path = self.root / ".lock"
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            deadline = time.monotonic() + timeout
            while True:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except OSError as e:
                    if e.errno not in (errno.EAGAIN, errno.EACCES):
                        raise
                    if time.monotonic() >= deadline:
                        try:
                            holder = path.read_text().strip() or "unknown"
                        except OSError:
                            holder = "unknown"
                        raise RegistryError(
                            f"registry {self.root} is locked by pid {holder} (waited {timeout:g} s)"
                            f"; wait for that run to finish (or stop it) and retry, or raise the "
                            f"lock timeout"
                        ) from None
                    time.sleep(0.02)
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            _HELD[key] = [fd, 1]
            try:
                yield
            finally:
                del _HELD[key]
                os.ftruncate(fd, 0)
                fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)

    # ---- temp folders
    def clean_stale(self) -> list[Path]:
        """Remove temp folders whose writer died (its ``.tmp/<token>.lock`` is not flock-ed).

        Called by every writer under the registry lock; returns the removed folders.
        """
        removed: list[Path] = []
        if not self._tmp.is_dir():
            return removed
        with self.lock():
            for item in sorted(self._tmp.iterdir()):
                if item.suffix == ".lock":
                    folder = item.with_suffix("")
                    try:
                        fd = os.open(item, os.O_RDWR)
                    except FileNotFoundError:  # its writer just finished
                        continue
                    try:
                        try:
                            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                        except OSError:
                            continue  # its writer is alive
                        if folder.exists():
                            shutil.rmtree(folder, ignore_errors=True)
                            removed.append(folder)
                        item.unlink(missing_ok=True)
                    finally:
                        os.close(fd)
                elif item.is_dir() and not item.with_name(item.name + ".lock").exists():
                    shutil.rmtree(item, ignore_errors=True)
                    removed.append(item)
        return removed

    # ---- writing
    @contextlib.contextmanager
    def writer(
        self,
        stage: str,
        entry_id: str | None = None,
        *,
        parameters: Mapping[str, Any],
        inputs: Mapping[str, str],
        code_hash: str,
        code: Mapping[str, Any] | None = None,
    ) -> Iterator[Writer]:
        """Write a new entry atomically; yields a :class:`Writer` whose ``path`` is a temp folder.

        ``inputs`` maps an input stage name to the id (or a role name to ``"<stage>/<id>"``) of
        an existing entry; external files belong in ``parameters``. ``entry_id``, if given, must
        equal :func:`ssm_lib.pipeline.hashing.entry_id` of the rest (it is computed if omitted).
        ``code`` (optional) records what ``code_hash`` covers (:meth:`StageCode.record
        <ssm_lib.pipeline.hashing.StageCode.record>`) in meta.json; it is not part of the id.

        On success, meta.json is written, files are fsync-ed and the folder is renamed to
        ``<root>/<stage>/<id>/``. If the entry exists when the block starts,
        :class:`EntryExistsError` is raised (reuse it with :meth:`entry`); if an identical entry
        was committed by another run while this one worked, this run's files are discarded and
        ``w.entry`` is the existing entry (``w.reused`` is True). On an exception the temp
        folder is removed and the exception propagates. The registry lock is held only while
        creating the temp folder and while committing, so long computations do not block others.
        """
        _check_stage(stage)
        parameters = json.loads(canonical_json(dict(parameters)))
        inputs = {str(k): str(v) for k, v in dict(inputs).items()}
        expected = _compute_id(stage, parameters, inputs, code_hash)
        if entry_id is not None and entry_id != expected:
            raise RegistryError(
                f"entry id {entry_id!r} for stage {stage!r} does not match its parameters, inputs "
                f"and code hash (expected {expected}); compute it with "
                "ssm_lib.pipeline.hashing.entry_id"
            )
        eid = expected
        for role, ref in inputs.items():
            istage, iid = self._input_key(role, ref)
            if not self.exists(istage, iid):
                raise RegistryError(
                    f"input {role}={ref!r} of stage {stage!r} is not an entry of "
                    f"registry {self.root}; run stage {istage!r} first"
                )
        if self.exists(stage, eid):
            raise EntryExistsError(
                f"entry {stage}/{eid} exists already in {self.root}; entries are never "
                f"overwritten: reuse it with Registry.entry({stage!r}, {eid!r})"
            )

        self.clean_stale()
        with self.lock():
            self._tmp.mkdir(parents=True, exist_ok=True)
            token = f"{stage}-{eid}-{secrets.token_hex(6)}"
            lock_path = self._tmp / f"{token}.lock"
            tmp_fd = os.open(lock_path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
            fcntl.flock(tmp_fd, fcntl.LOCK_EX)
            os.pwrite(tmp_fd, f"{os.getpid()}\n".encode(), 0)
            tmp = self._tmp / token
            tmp.mkdir()
        w = Writer(self, stage, eid, tmp, parameters, inputs, code_hash, code)
        try:
            try:
                yield w
                self._commit(w)
            except BaseException:
                shutil.rmtree(tmp, ignore_errors=True)
                raise
            finally:
                if tmp.exists():  # not renamed: discarded duplicate
                    shutil.rmtree(tmp, ignore_errors=True)
        finally:
            lock_path.unlink(missing_ok=True)
            os.close(tmp_fd)

    def _commit(self, w: Writer) -> None:
        w.end_time = _utcnow()
        meta = w.meta()
        (w.path / META).write_text(_meta_text(meta), encoding="utf-8")
        for rel in _list_files(w.path):
            _fsync_path(w.path / rel)
        for d in sorted({(w.path / rel).parent for rel in _list_files(w.path)}, reverse=True):
            _fsync_path(d)
        target = self.entry_path(w.stage, w.id)
        with self.lock():
            if target.exists():
                w.reused = True
            else:
                target.parent.mkdir(parents=True, exist_ok=True)
                os.rename(w.path, target)
                _fsync_path(target.parent)
        w.entry = self.entry(w.stage, w.id)

    # ---- reading
    @staticmethod
    def _input_key(role: str, ref: str) -> EntryKey:
        if "/" in ref:
            stage, _, iid = ref.partition("/")
            return EntryKey(stage, iid)
        return EntryKey(role, ref)

    def exists(self, stage: str, id: str) -> bool:
        """True if ``<root>/<stage>/<id>/meta.json`` exists (a committed entry)."""
        return bool(_ID_RE.match(id)) and (self.entry_path(stage, id) / META).is_file()

    def ids(self, stage: str) -> list[str]:
        """Ids of the committed entries of ``stage``, sorted."""
        d = self.root / _check_stage(stage)
        if not d.is_dir():
            return []
        return sorted(p.name for p in d.iterdir() if _ID_RE.match(p.name) and (p / META).is_file())

    def stages(self) -> list[str]:
        """Stages that have at least one entry."""
        if not self.root.is_dir():
            return []
        return sorted(
            p.name
            for p in self.root.iterdir()
            if p.is_dir()
            and _STAGE_RE.match(p.name)
            and p.name not in _RESERVED_STAGES
            and self.ids(p.name)
        )

    def list_entries(self, stage: str | None = None) -> list[EntryKey]:
        """(stage, id) of every committed entry (of ``stage``), sorted; temp folders are ignored."""
        stages = [_check_stage(stage)] if stage is not None else self.stages()
        return [EntryKey(s, i) for s in stages for i in self.ids(s)]

    def resolve(self, stage: str, ref: str) -> str:
        """The id named by ``ref``: a full id, a ref name (``refs/<stage>/<name>``), or an
        unambiguous id prefix, tried in that order."""
        _check_stage(stage)
        if _ID_RE.match(ref) and self.exists(stage, ref):
            return ref
        if _NAME_RE.match(ref):
            rp = self._ref_path(stage, ref)
            if rp.is_file():
                rid = rp.read_text(encoding="utf-8").strip()
                if not self.exists(stage, rid):
                    raise RegistryError(
                        f"ref {stage}/{ref} points at {rid!r}, which is not an "
                        f"entry of {self.root}; set it again with set_ref"
                    )
                return rid
        if re.fullmatch(r"[0-9a-f]+", ref):
            matches = [i for i in self.ids(stage) if i.startswith(ref)]
            if len(matches) == 1:
                return matches[0]
            if len(matches) > 1:
                raise RegistryError(
                    f"id prefix {ref!r} of stage {stage!r} is ambiguous "
                    f"({', '.join(matches)}); give more characters"
                )
        if _ID_RE.match(ref) and self.entry_path(stage, ref).is_dir():
            raise RegistryError(
                f"entry folder {self.entry_path(stage, ref)} has no {META}: it is "
                "not a committed entry; delete the folder and rerun the stage"
            )
        raise RegistryError(
            f"no entry {ref!r} in stage {stage!r} of {self.root} (not an id, id "
            f"prefix or ref name); see `ssm registry list {stage}`"
        )

    def _read_meta(self, stage: str, id: str) -> dict[str, Any]:
        path = self.entry_path(stage, id) / META
        try:
            meta = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise RegistryError(
                f"entry {stage}/{id} ({path.parent}) has no {META}; it is not a "
                "committed entry: delete the folder and rerun the stage"
            ) from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise RegistryError(
                f"{META} of entry {stage}/{id} ({path}) is corrupt: {e}; delete "
                "the entry folder and rerun the stage"
            ) from None
        if not isinstance(meta, dict) or meta.get("id") != id or meta.get("stage") != stage:
            raise RegistryError(
                f"{META} of entry {stage}/{id} ({path}) does not describe this "
                "entry (wrong stage/id or not an object); delete the entry folder "
                "and rerun the stage"
            )
        if meta.get("schema_version") != SCHEMA_VERSION:
            raise RegistryError(
                f"entry {stage}/{id} has schema_version "
                f"{meta.get('schema_version')!r}; this ssm_lib reads "
                f"{SCHEMA_VERSION}: upgrade ssm_lib or rerun the stage"
            )
        return meta

    def entry(self, stage: str, ref: str) -> Entry:
        """The committed entry named by ``ref`` (id, id prefix or ref name)."""
        eid = self.resolve(stage, ref)
        return Entry(stage, eid, self.entry_path(stage, eid), self._read_meta(stage, eid))

    def checked_entry(self, stage: str, id: str) -> Entry:
        """The entry ``stage/id`` after checking that it is whole: its meta.json is readable and
        describes it, its id is the hash of what meta.json records, and every file it lists has
        the recorded size and sha256. Raises :class:`CorruptEntryError` otherwise; use it before
        an entry is reused instead of recomputed."""
        try:
            meta = self._read_meta(stage, id)
        except RegistryError as exc:
            raise CorruptEntryError(stage, id, META, str(exc).split(";")[0]) from None
        try:
            recomputed = entry_id(stage, meta["parameters"], meta["inputs"], meta["code_hash"])
        except (KeyError, TypeError, ValueError):
            recomputed = None
        if recomputed != id:
            raise CorruptEntryError(
                stage, id, META, "its id is not the hash of its parameters, inputs and code"
            )
        entry = Entry(stage, id, self.entry_path(stage, id), meta)
        entry.check()
        entry.check_parts()
        return entry

    def incomplete(self, stage: str, id: str) -> bool:
        """True if ``<root>/<stage>/<id>/`` exists without a meta.json (not a committed entry,
        e.g. a folder copied in part): it blocks the commit of that entry."""
        path = self.entry_path(stage, id)
        return path.is_dir() and not (path / META).exists()

    def writable(self) -> bool:
        """Whether this process may create files in the registry (False on a read-only mount
        or without write permission)."""
        probe = self.root
        while not probe.exists():
            probe = probe.parent
        return os.access(probe, os.W_OK)

    # ---- refs
    def set_ref(self, stage: str, name: str, id: str) -> None:
        """Point ``refs/<stage>/<name>`` at entry ``id`` (atomic: temp file + rename)."""
        eid = self.resolve(stage, id)
        path = self._ref_path(stage, name)
        if self.get_ref(stage, name) == eid:
            return  # nothing to write (and a read-only registry stays usable)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{name}.{secrets.token_hex(6)}.tmp")
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(eid + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        _fsync_path(path.parent)

    def get_ref(self, stage: str, name: str) -> str | None:
        """The id a ref points at, or None if the ref does not exist."""
        path = self._ref_path(stage, name)
        return path.read_text(encoding="utf-8").strip() if path.is_file() else None

    def refs(self, stage: str | None = None) -> dict[str, dict[str, str]]:
        """{stage: {ref name: id}}."""
        base = self.root / "refs"
        out: dict[str, dict[str, str]] = {}
        if not base.is_dir():
            return out
        for sdir in sorted(base.iterdir()):
            if not sdir.is_dir() or (stage is not None and sdir.name != stage):
                continue
            names = {
                p.name: p.read_text(encoding="utf-8").strip()
                for p in sorted(sdir.iterdir())
                if p.is_file() and not p.name.startswith(".")
            }
            if names:
                out[sdir.name] = names
        return out

    # ---- lineage, verify, export
    def lineage(self, stage: str, ref: str) -> list[EntryKey]:
        """The entry and its ancestors following ``inputs``: [(stage, id), ...], the entry first,
        then breadth-first, each ancestor once."""
        start = EntryKey(stage, self.resolve(stage, ref))
        out, queue, seen = [], [start], {start}
        while queue:
            key = queue.pop(0)
            out.append(key)
            if not self.exists(*key):
                raise RegistryError(
                    f"lineage of {stage}/{start.id}: ancestor {key.stage}/"
                    f"{key.id} is missing from {self.root}; the registry is "
                    "incomplete (was an entry deleted?)"
                )
            for role, iref in sorted(self._read_meta(*key).get("inputs", {}).items()):
                parent = self._input_key(role, iref)
                if parent not in seen:
                    seen.add(parent)
                    queue.append(parent)
        return out

    def verify(self, stage: str | None = None) -> list[Problem]:
        """Re-hash every file of every entry; return the problems (empty list: all good).

        Checks meta.json is present, parseable and matches its folder, that its id matches the
        hash of its stage/parameters/inputs/code_hash, that every listed file exists with the
        recorded size and sha256, that no unlisted file exists, and that refs point at entries.
        """
        problems: list[Problem] = []
        stages = (
            [_check_stage(stage)]
            if stage
            else (
                sorted(
                    p.name
                    for p in self.root.iterdir()
                    if p.is_dir() and _STAGE_RE.match(p.name) and p.name not in _RESERVED_STAGES
                )
                if self.root.is_dir()
                else []
            )
        )
        for s in stages:
            if not (self.root / s).is_dir():
                continue
            for folder in sorted((self.root / s).iterdir()):
                ep = str(folder)
                if not folder.is_dir() or not _ID_RE.match(folder.name):
                    problems.append(Problem(ep, None, "unexpected item in the stage folder"))
                    continue
                try:
                    meta = self._read_meta(s, folder.name)
                except RegistryError as e:
                    problems.append(Problem(ep, META, str(e)))
                    continue
                try:
                    recomputed = entry_id(s, meta["parameters"], meta["inputs"], meta["code_hash"])
                except (KeyError, TypeError, ValueError) as e:
                    problems.append(Problem(ep, META, f"incomplete meta: {e}"))
                    continue
                if recomputed != folder.name:
                    problems.append(
                        Problem(
                            ep,
                            META,
                            "id does not match the hash of stage, parameters, inputs and code_hash",
                            folder.name,
                            recomputed,
                        )
                    )
                files = meta.get("files", {})
                for rel, rec in sorted(files.items()):
                    p = folder / rel
                    if not p.is_file():
                        problems.append(Problem(ep, rel, "file is missing"))
                        continue
                    digest, size = _sha256_file(p)
                    if size != rec.get("size"):
                        problems.append(Problem(ep, rel, "size changed", rec.get("size"), size))
                    if digest != rec.get("sha256"):
                        problems.append(
                            Problem(ep, rel, "sha256 changed", rec.get("sha256"), digest)
                        )
                for rel in _list_files(folder):
                    if rel != META and rel not in files:
                        problems.append(Problem(ep, rel, "file not listed in meta.json"))
                problems += self._part_problems(Entry(s, folder.name, folder, meta))
        for s, names in self.refs().items():
            for name, rid in names.items():
                if not (_STAGE_RE.match(s) and self.exists(s, rid)):
                    problems.append(
                        Problem(
                            str(self.root / "refs" / s / name),
                            None,
                            "ref points at a missing entry",
                            None,
                            rid,
                        )
                    )
        return problems

    def _part_problems(self, entry: Entry) -> list[Problem]:
        """The problems of the parts a per-sample entry lists (:mod:`ssm_lib.pipeline.parts`)."""
        from ssm_lib.pipeline.parts import CorruptPartError, PartStore

        if not entry.has_parts:
            return []
        try:
            index = entry.part_index()
        except RegistryError as e:
            return [Problem(str(entry.path), "parts.json", str(e))]
        store, out = PartStore(self.root), []
        for sample, rec in index.get("parts", {}).items():
            try:
                store.check(entry.stage, rec["key"], rec["sha256"])
                for base in store.bases(entry.stage, rec["key"]):  # what a read puts under it
                    store.check(*base)
            except (CorruptPartError, KeyError, ValueError) as e:
                out.append(Problem(str(entry.path), f"part of {sample}", str(e)))
        return out

    def repair(self, problems: list[Problem] | None = None) -> tuple[list[Path], list[str]]:
        """Move every entry folder :meth:`verify` finds a problem with aside, into
        ``<root>/.corrupt/`` (nothing is deleted), and remove the refs that then point at no
        entry, so the next run recomputes those entries. Returns (moved folders, removed refs).
        """
        problems = self.verify() if problems is None else problems
        bad = sorted(
            {
                Path(p.entry)
                for p in problems
                if Path(p.entry).parent.parent == self.root and Path(p.entry).parent.name != "refs"
            }
        )
        moved: list[Path] = []
        removed: list[str] = []
        with self.lock():
            for folder in bad:
                if not folder.exists():
                    continue
                dest = (
                    self.root
                    / ".corrupt"
                    / (
                        f"{folder.parent.name}-{folder.name}-"
                        f"{_dt.datetime.now(_dt.UTC).strftime('%Y%m%dT%H%M%S')}-"
                        f"{secrets.token_hex(3)}"
                    )
                )
                dest.parent.mkdir(parents=True, exist_ok=True)
                os.rename(folder, dest)
                moved.append(dest)
            for s, names in self.refs().items():
                for name, rid in names.items():
                    if not (_STAGE_RE.match(s) and self.exists(s, rid)):
                        (self.root / "refs" / s / name).unlink(missing_ok=True)
                        removed.append(f"{s}/{name}")
        return moved, removed

    # ---- garbage collection
    def _writers_alive(self) -> bool:
        """Whether a run is writing an entry now (a ``.tmp/<token>.lock`` that is flock-ed)."""
        if not self._tmp.is_dir():
            return False
        for item in self._tmp.glob("*.lock"):
            try:
                fd = os.open(item, os.O_RDWR)
            except FileNotFoundError:
                continue
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                fcntl.flock(fd, fcntl.LOCK_UN)
            except OSError:
                return True
            finally:
                os.close(fd)
        return False

    def gc(self, apply: bool = False) -> GcPlan:
        """What no ref reaches, as ``dvc gc`` finds it: the entries outside the lineage of every
        ref (``latest`` and tags) and the stored parts no kept entry lists. Removed only with
        ``apply`` (under the registry lock, refused while a run writes to the registry: its
        parts are in the store before its entry is)."""
        from ssm_lib.pipeline.parts import PartStore

        with self.lock():
            kept: set[EntryKey] = set()
            for s, names in self.refs().items():
                for rid in names.values():
                    if _STAGE_RE.match(s) and self.exists(s, rid):
                        kept |= set(self.lineage(s, rid))
            store, parts_kept = PartStore(self.root), set()
            for key in kept:
                e = self.entry(*key)
                parts_kept |= {(key.stage, k) for k in e.part_keys().values()}
            for stage, k in list(parts_kept):  # and the parts theirs are stored as changes of
                parts_kept |= set(store.bases(stage, k))
            plan = GcPlan()
            for key in self.list_entries():
                (plan.kept if key in kept else plan.entries).append(
                    (key.stage, key.id, _folder_size(self.entry_path(*key)))
                )
            for stage, k in store.keys():
                target = plan.parts_kept if (stage, k) in parts_kept else plan.parts
                target.append((stage, k, _folder_size(store.path(stage, k))))
            if apply and (plan.entries or plan.parts):
                if self._writers_alive():
                    raise RegistryError(
                        f"a run is writing to {self.root}: run `ssm registry gc` again when it "
                        "has finished (its new parts are not listed by any entry yet)"
                    )
                for stage, eid, _ in plan.entries:
                    shutil.rmtree(self.entry_path(stage, eid))
                for stage, k, _ in plan.parts:
                    shutil.rmtree(store.path(stage, k))
                plan.applied = True
        return plan

    def export(self, stage: str, ref: str, out_file: str | os.PathLike, name: str = "data") -> Path:
        """Write one self-describing netCDF file: the entry's dataset ``name`` with attrs
        ``registry_entry`` ("stage/id"), ``registry_meta`` (its meta.json) and
        ``registry_lineage`` (JSON list of every ancestor's meta, the entry first)."""
        entry = self.entry(stage, ref)
        ds = entry.open_dataset(name)
        lineage = [self._read_meta(*k) for k in self.lineage(stage, entry.id)]
        ds.attrs["registry_entry"] = f"{stage}/{entry.id}"
        ds.attrs["registry_meta"] = canonical_json(entry.meta)
        ds.attrs["registry_lineage"] = canonical_json(lineage)
        out = Path(out_file)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(f".{out.name}.{secrets.token_hex(6)}.tmp")
        try:
            ds.to_netcdf(tmp, engine="netcdf4")
            os.replace(tmp, out)
        finally:
            tmp.unlink(missing_ok=True)
        return out
