"""Output files and folders: checked before any work, written atomically, never over
an input, never over an existing file unless asked, strict JSON.

One policy for every output of the package (`FitResult.to_json`, `Diagnosis.to_json`,
`BatchResult.to_json`, `write_flights`, `write_report`, the CLI's ``--json``,
``--out`` and ``--report``):

- `check_output` runs before any long work and again at write time: the path is not
  empty, not an input data file, not a folder or a special file (FIFO, device,
  socket), its name fits the file system's limit, its folder exists and accepts a
  new file (probed by creating one), and it does not exist unless `replace` is given;
- `write_text` writes a temporary file beside the target and moves it into place:
  without `replace` by a create-exclusive link, so a file that appeared at the path
  meanwhile (another run, another program) is never overwritten; a crash leaves no
  half-written output;
- temporaries are named ``.freeflight-<pid>-<random>.tmp`` (folders ``...`` with
  ``.old`` for a report being replaced); `clean_stale` removes those whose process is
  gone (killed mid-write), on the next write into that folder;
- `dumps` is JSON without NaN or infinity: a non-finite number becomes ``null`` and
  the paths of such values are listed under ``"non_finite"`` with what they were
  (an empty object when every number is finite).
"""

from __future__ import annotations

import errno
import functools
import json
import math
import os
import pathlib
import re
import secrets
import shutil
import stat

from ._errors import DataError

#: Name of temporaries and staging folders: ``.freeflight-<pid>-<random>.<kind>``.
_TEMPORARY = re.compile(r"^\.freeflight-(\d+)-[0-9a-f]+\.(tmp|old)$")


def same_file(a, b) -> bool:
    """Whether paths `a` and `b` name one file (False when `b` is None)."""
    if a is None or b is None:
        return False
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them does not exist (yet)
        return pathlib.Path(a).resolve() == pathlib.Path(b).resolve()


def _name_limit(folder: pathlib.Path) -> int:
    try:
        return int(os.pathconf(folder, "PC_NAME_MAX"))
    except (OSError, ValueError, AttributeError):
        return 255


def temporary_name(kind: str = "tmp") -> str:
    """A fresh name for a temporary of this process (see `clean_stale`)."""
    return f".freeflight-{os.getpid()}-{secrets.token_hex(4)}.{kind}"


def _probe(folder: pathlib.Path, label: str) -> None:
    """Create and remove a file in `folder`: the only sure test that it accepts one."""
    probe = folder / temporary_name()
    try:
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
    except OSError as exc:
        raise DataError(f"{label}: cannot create files in {folder} ({exc.strerror or exc})") from None
    os.unlink(probe)


def check_output(path, *, label: str, inputs=(), replace: bool = False, how: str = "overwrite=True",
                 folder: bool = False) -> pathlib.Path:
    """Check that `path` can be written, before any work; return it as a `Path`.

    **Arguments:** `label` names the output in messages, before the path (``"--json"``,
    ``"to_json"``); `inputs`: data files that must survive; `replace`: allow replacing
    an existing output; `how`: what the user passes to allow it (``"--force"``);
    `folder`: the output is a folder (a report), else a file.

    Raises `DataError` (one line) naming the path and the reason.
    """
    if path is None or not str(os.fspath(path)).strip():
        raise DataError(f"{label}: the path is empty")
    path = pathlib.Path(path)
    where = f"{label} {path}"
    for source in inputs:
        if same_file(path, source):
            raise DataError(f"{where}: refusing to write over the input data file {source}")
    length, limit = len(os.fsencode(path.name)), _name_limit(path.parent if path.parent.is_dir() else pathlib.Path("."))
    if length > limit:
        raise DataError(f"{where}: the file name is {length} bytes long; this file system allows {limit}")
    if not path.parent.is_dir():
        raise DataError(f"{where}: folder {path.parent} does not exist")
    if os.path.lexists(path):
        mode = (path.stat() if path.exists() else path.lstat()).st_mode  # a dangling link: itself
        if folder != stat.S_ISDIR(mode):
            raise DataError(f"{where}: exists and is not a folder" if folder else f"{where}: is a folder")
        if not folder and not stat.S_ISREG(mode):
            raise DataError(f"{where}: is not a regular file (a FIFO, device, socket or broken link); "
                            "refusing to replace it")
        if not folder and not replace:
            raise DataError(f"{where} exists; pass {how} to replace it")
    _probe(path.parent, where)
    return path


def clean_stale(folder) -> None:
    """Remove the temporaries of freeflight processes that no longer run from `folder`
    (left by a run killed while writing)."""
    try:
        entries = list(pathlib.Path(folder).iterdir())
    except OSError:
        return
    for entry in entries:
        match = _TEMPORARY.match(entry.name)
        if match is None or _alive(int(match.group(1))):
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            try:
                entry.unlink()
            except OSError:
                pass


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # exists, owned by someone else
        return True
    return True


def write_text(path, text: str, *, label: str, inputs=(), replace: bool = False,
               how: str = "overwrite=True") -> pathlib.Path:
    """Write `text` to `path` atomically, with the checks of `check_output` repeated
    now; return the path. Without `replace`, a file that appeared at `path` since the
    check is left alone and reported."""
    path = check_output(path, label=label, inputs=inputs, replace=replace, how=how)
    clean_stale(path.parent)
    temporary = path.parent / temporary_name()
    try:
        # 0o666 lets the umask decide the permissions, as for a plain open().
        with open(os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666), "w", encoding="utf-8",
                  newline="") as stream:
            stream.write(text)
        publish_file(temporary, path, label=label, replace=replace, how=how)
    except OSError as exc:
        raise DataError(f"{label} {path}: cannot write ({exc.strerror or exc})") from None
    finally:
        if os.path.lexists(temporary):
            os.unlink(temporary)
    return path


def publish_file(temporary: pathlib.Path, path: pathlib.Path, *, label: str, replace: bool, how: str) -> None:
    """Move the finished `temporary` to `path`: replacing it if `replace`, else only
    if nothing is there (create-exclusive)."""
    if replace:
        os.replace(temporary, path)
        return
    try:
        os.link(temporary, path)  # fails if path exists: the atomic create-exclusive
    except FileExistsError:
        raise DataError(f"{label} {path} was created by someone else while freeflight worked; "
                        f"left alone (pass {how} to replace it)") from None
    except OSError as exc:
        if exc.errno not in (errno.EPERM, errno.EOPNOTSUPP, errno.EXDEV, errno.EMLINK, errno.ENOSYS):
            raise
        try:  # a file system without hard links: claim the name, then move over the claim
            os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        except FileExistsError:
            raise DataError(f"{label} {path} was created by someone else while freeflight worked; "
                            f"left alone (pass {how} to replace it)") from None
        os.replace(temporary, path)


# -- strict JSON ---------------------------------------------------------------------------


def dumps(payload: dict, *, indent: int | None = 2) -> str:
    """`payload` as strict JSON: non-finite numbers become ``null`` and are listed under
    ``"non_finite"`` (``{"history[3]": "inf"}``, empty when there are none) so a reader
    knows why they are null."""
    replaced: dict[str, str] = {}

    def clean(value, where):
        if isinstance(value, dict):
            return {k: clean(v, f"{where}.{k}" if where else str(k)) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [clean(v, f"{where}[{i}]") for i, v in enumerate(value)]
        if isinstance(value, float) and not math.isfinite(value):
            replaced[where] = repr(value)
            return None
        return value

    cleaned = clean(payload, "")
    cleaned["non_finite"] = replaced
    return json.dumps(cleaned, indent=indent, allow_nan=False)


def to_json(payload: dict, path=None, *, indent: int | None = 2, overwrite: bool = False, inputs=()) -> str:
    """The `to_json` of every result: `dumps`, and written to `path` when given (see
    `write_text`; an existing file only with `overwrite`, an input file never)."""
    text = dumps(payload, indent=indent)
    if path is not None:
        write_text(path, text + "\n", label="to_json", inputs=inputs, replace=overwrite)
    return text


def provenance(flights=None) -> dict:
    """Where a result came from, for its JSON: the input file and the SHA-256 of its
    bytes as read (None when the flights were not read from a file), the versions of
    freeflight and of the libraries that computed it, and when the JSON was made
    (``created``, UTC, ISO 8601 to the second). The command line adds the command
    (``command``); a Python caller's options are in the result itself (the fixed
    values, the per-flight names, the solver, the noise model)."""
    import datetime

    created = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    return {"input": getattr(flights, "source", None), "input_sha256": getattr(flights, "sha256", None),
            **_versions(), "created": created}


@functools.cache
def _versions() -> dict:
    """The versions `provenance` records (read once per process: a diagnosis's JSON
    holds a fit for every candidate)."""
    import platform
    from importlib import metadata

    import freeflight

    def version(package):
        try:
            return metadata.version(package)
        except metadata.PackageNotFoundError:
            return None

    return {"freeflight": freeflight.__version__,
            **{name: version(name) for name in ("jax", "jaxlib", "diffrax", "optimistix", "numpy")},
            "python": platform.python_version()}
