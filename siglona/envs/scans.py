"""The scanned household items of the paper's training set: source, local folders, cache, fetch.

The 26 items are the folders of ``SigLoMaGym/obj_set/`` in the paper authors' repository
(:data:`SCAN_REPO`, MIT licence), pinned at :data:`SCAN_COMMIT`. Each item is one mesh file:
``visual.ply`` (dense surface scan), or ``collision.obj`` (coarse hull) for the four items that
have no ``visual.ply`` in that commit's copy (see :data:`SCAN_FILES`, which also holds the sha256
and size of every file).

Where the files are read from, first match wins (:func:`resolve_objects_dir`):

1. the ``objects_dir`` argument (``task.objects.objects_dir``),
2. the environment variable ``SIGLONA_OBJECTS``,
3. ``../shared/objects`` beside a source checkout of siglona (tests and CI),
4. the user cache, ``$XDG_CACHE_HOME/siglona/objects`` (default ``~/.cache/siglona/objects``):
   a missing item is downloaded there on first use from :data:`SCAN_URL_BASE` (or the base
   in ``SIGLONA_OBJECTS_URL``), written atomically and checked against its sha256.

Folders 1-3 are the user's own copy and are read as they are; the cache is checked by hash.
For a machine without network, ``python -m siglona.envs.objects fetch --dest DIR`` fills a folder
(from the URLs, or from ``--source`` a local copy or a ``.tar``/``.zip`` of the ``obj_set`` layout),
and ``python -m siglona.envs.objects list`` shows what is where.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
import tarfile
import tempfile
import urllib.error
import urllib.request
import zipfile
from pathlib import Path

__all__ = [
    "SCAN_REPO", "SCAN_COMMIT", "SCAN_URL_BASE", "SCAN_FILES", "OBJECTS_ENV_VAR", "URL_ENV_VAR",
    "ScanError", "cache_dir", "checkout_objects_dir", "resolve_objects_dir", "scan_url", "scan_path",
    "sha256_file", "fetch", "main",
]

SCAN_REPO = "EreYui/SigLoMa-Code"
#: The commit of :data:`SCAN_REPO` whose ``obj_set`` files :data:`SCAN_FILES` describes.
SCAN_COMMIT = "5a2e601dbf4e67ee5e9151ea6e4cc52e46a679f0"
SCAN_URL_BASE = f"https://raw.githubusercontent.com/{SCAN_REPO}/{SCAN_COMMIT}/SigLoMaGym/obj_set"
OBJECTS_ENV_VAR = "SIGLONA_OBJECTS"
URL_ENV_VAR = "SIGLONA_OBJECTS_URL"
FETCH_COMMAND = "python -m siglona.envs.objects fetch"

#: Item (folder of ``obj_set``) -> (file, sha256, size in bytes). blue_cup, green_cup and
#: orange_cup share one scan (they differ only in their texture, which siglona does not read).
SCAN_FILES: dict[str, tuple[str, str, int]] = {
    "blue_cup": ("visual.ply", "68100aa95207bf751bd67790ad6207499d2da532664bd2b3ecadd63c39bac4a3", 1120438),
    "blue_tea_box": ("collision.obj", "12ea907829af19c27a3418595b3c107c986c9894f8201771b93074d61bf620c0", 6895),
    "bowl": ("visual.ply", "b5c72027dfc1293841ea9a68dd2a50ec474d31c391b317f6b8ecc61ca2822535", 1732972),
    "cleanser": ("collision.obj", "515b7d9adc823261cf5c8eb55c73f87ea05ea2ad75d985dca969b6112bb55180", 14092),
    "clear_box": ("visual.ply", "2fbc88686562467f8be8c9ebf617ffd741b2dc385e78a10d476947cccc908892", 1527299),
    "conditioner": ("visual.ply", "79c6e39b98994b59f7c4710e1595710db87cf92920f66ce45e6f935d5b49aab0", 1914168),
    "doraemon_bowl": ("visual.ply", "eba535d0f0fe802242a00283c7c8b10da7987c7922132a8da970a13503f95707", 2120429),
    "glue_2": ("visual.ply", "ecd08a200592bdf1495fbabfcb1a056dfb3636676556ab3ba2679d25034b160c", 540404),
    "green_bowl": ("visual.ply", "1fcfbf7c0c3210b01a3fcdb65fc0444eb3b7a2abb5d421b3f503ae3d5d1da3fd", 560493),
    "green_cup": ("visual.ply", "68100aa95207bf751bd67790ad6207499d2da532664bd2b3ecadd63c39bac4a3", 1120438),
    "lipton_tea": ("visual.ply", "6e67e0e6b8d3068003a981e9450540e67aca3a465b90510eaa7f9f4168220320", 560493),
    "mug": ("visual.ply", "42c1f9c9711d58de8c782fb944a128e732b232e6b9d9a895146e6d90e0730559", 1736633),
    "orange_cup": ("visual.ply", "68100aa95207bf751bd67790ad6207499d2da532664bd2b3ecadd63c39bac4a3", 1120438),
    "pink_tea_box": ("collision.obj", "6eb59b3888820c72c2a64d7c503d777c696bf92d7f018e7b940b569bfe611ca6", 6891),
    "plastic_apple": ("visual.ply", "eab48db4a802b07d30c78f547e94eee1cd005c5436003b43181982c4a5b4e6a9", 885140),
    "plastic_banana": ("visual.ply", "e7e378c531659fc403afffa968c77ecc27bca7d27dfd204ba81960519c4434fe", 1736908),
    "plastic_lemon": ("visual.ply", "df1e0a5e06f6ff7a2d76b8c274c1cf98aa8571fde620071b72f24a11af341bb5", 754049),
    "plastic_orange": ("visual.ply", "26d546c90158f0db2fd74420c05543d69e4f2e77689983569b42bdd8e32aebf7", 754049),
    "plastic_peach": ("visual.ply", "162d968d41ed64d33126335982b83337c304d2b4948c8e77b90ffe9a3949bd67", 754049),
    "power_drill": ("visual.ply", "d1bd12c027e526c83e0f6f8356f82b8008ac81ade6ea7b605a3eb051b34f5bf2", 560381),
    "shampoo": ("visual.ply", "53a57814d759cadb2abf5fd35b816a1e56bb3a14815648891f56f97af312a481", 1080405),
    "soap_dish": ("visual.ply", "e07ca627bcaeaf6be0a258b6ecc167f2157f1729a29a26a66596679d30608110", 559989),
    "sugar_box": ("visual.ply", "8bd0e8599130730a12ebe904a6d91ae36d2d3da41d1f728d9b06a32b4937ce5a", 1745913),
    "suger_1": ("visual.ply", "51fcd6a7c5baee880649ed8ac30487304283c4864c688ed23c8ae5d4a5af733b", 1589485),
    "suger_2": ("visual.ply", "4f3a03c1143fdcaa29a45a04f20268f4d31cd9c5f7381d1533798903c19c123e", 1589908),
    "suger_3": ("collision.obj", "a88b9918394c98ec4513384f07c99d7dc08f4c1e201df3b6b55770653d8200ef", 6969),
}

ARCHIVE_SUFFIXES = (".tar", ".tar.gz", ".tgz", ".tar.bz2", ".tbz2", ".tar.xz", ".txz", ".zip")


class ScanError(RuntimeError):
    """A scanned item that cannot be had: download failed, wrong hash, missing from a source."""


def _hint(name: str) -> str:
    file = SCAN_FILES[name][0]
    return (f"set ${OBJECTS_ENV_VAR} to a folder holding {name}/{file} (the obj_set/ folder of {SCAN_REPO} "
            f"at {SCAN_COMMIT[:8]}), or run `{FETCH_COMMAND}` (add --source DIR_OR_ARCHIVE on a machine "
            "without network)")


def _check_name(name: str) -> None:
    if name not in SCAN_FILES:
        raise KeyError(f"unknown scanned object {name!r}; known: {', '.join(SCAN_FILES)}")


# ---------------------------------------------------------------------------- where the files are
def cache_dir() -> Path:
    """``$XDG_CACHE_HOME/siglona/objects``, or ``~/.cache/siglona/objects`` without that variable."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "siglona" / "objects"


def checkout_objects_dir() -> Path | None:
    """``../shared/objects`` beside the source checkout this package runs from, if both exist
    (an installed package has no checkout: None)."""
    root = Path(__file__).resolve().parents[2]
    shared = root.parent / "shared" / "objects"
    if (root / "pyproject.toml").is_file() and shared.is_dir():
        return shared
    return None


def resolve_objects_dir(objects_dir=None) -> tuple[Path, str]:
    """``(folder, how)``: the folder scanned items are read from and which rule chose it
    (``"objects_dir"``, ``"$SIGLONA_OBJECTS"``, ``"checkout"`` or ``"cache"``; see the module)."""
    if objects_dir:
        return Path(objects_dir).expanduser(), "objects_dir"
    env = os.environ.get(OBJECTS_ENV_VAR)
    if env:
        return Path(env).expanduser(), f"${OBJECTS_ENV_VAR}"
    shared = checkout_objects_dir()
    if shared is not None:
        return shared, "checkout"
    return cache_dir(), "cache"


def scan_url(name: str, url_base: str | None = None) -> str:
    """URL of item ``name``'s file under ``url_base`` (default ``$SIGLONA_OBJECTS_URL``, else
    :data:`SCAN_URL_BASE`); any scheme urllib opens (``https://``, ``file://``)."""
    _check_name(name)
    base = url_base or os.environ.get(URL_ENV_VAR) or SCAN_URL_BASE
    return f"{base.rstrip('/')}/{name}/{SCAN_FILES[name][0]}"


def scan_path(name: str, objects_dir=None, *, url_base: str | None = None) -> Path:
    """The local file of scanned item ``name`` (a folder of :data:`SCAN_FILES`).

    From a folder of rules 1-3 the file must exist (else :class:`FileNotFoundError` naming it and
    what to do). In the cache a missing or corrupt file is downloaded first (:func:`fetch`).
    """
    _check_name(name)
    folder, how = resolve_objects_dir(objects_dir)
    path = folder / name / SCAN_FILES[name][0]
    if how != "cache":
        if not path.is_file():
            raise FileNotFoundError(f"scanned object {name!r}: {path} does not exist (folder from {how}); "
                                    + _hint(name))
        return path
    if path.is_file() and _matches(name, path):
        return path
    fetch(folder, names=[name], url_base=url_base, quiet=False)
    return path


# ---------------------------------------------------------------------------- hashes and writing
def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _matches(name: str, path: Path) -> bool:
    _, digest, size = SCAN_FILES[name]
    return path.stat().st_size == size and sha256_file(path) == digest


def _write_verified(name: str, stream, dest: Path, origin: str) -> None:
    """Copies ``stream`` into ``dest/<name>/<file>`` through a temporary file in that folder,
    renamed into place only if its sha256 is the pinned one (a reader never sees a partial file)."""
    file, digest, size = SCAN_FILES[name]
    target = dest / name / file
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{file}.", suffix=".part", dir=target.parent)
    try:
        h = hashlib.sha256()
        with os.fdopen(fd, "wb") as out:
            for block in iter(lambda: stream.read(1 << 20), b""):
                h.update(block)
                out.write(block)
        got = h.hexdigest()
        if got != digest:
            raise ScanError(
                f"scanned object {name!r}: {origin} has sha256 {got}, expected {digest} ({file}, {size} bytes, "
                f"{SCAN_REPO} at {SCAN_COMMIT[:8]}); the file is corrupt or another version. " + _hint(name))
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


# ---------------------------------------------------------------------------- sources
class _FolderSource:
    """A local copy of the ``obj_set`` layout: ``<root>/<name>/<file>``, or that layout anywhere
    below ``root`` (a checkout of the whole repository, say)."""

    def __init__(self, root: Path):
        self.root = root

    def open(self, name: str):
        file = SCAN_FILES[name][0]
        path = self.root / name / file
        if not path.is_file():
            found = sorted(self.root.glob(f"**/{name}/{file}"))
            if not found:
                raise ScanError(f"scanned object {name!r}: no {name}/{file} in {self.root}")
            path = found[0]
        return open(path, "rb"), str(path)

    def close(self):
        pass


class _ArchiveSource:
    """A ``.tar`` (any compression) or ``.zip`` holding ``<name>/<file>`` at any depth. Members are
    read, never extracted: their paths are not used on this machine."""

    def __init__(self, path: Path):
        self.path = path
        self.members: dict[str, object] = {}
        wanted = {f"{name}/{file}": name for name, (file, _, _) in SCAN_FILES.items()}
        if zipfile.is_zipfile(path):
            self.archive = zipfile.ZipFile(path)
            entries = [(i.filename, i) for i in self.archive.infolist() if not i.is_dir()]
            self._read = self.archive.open
        else:
            self.archive = tarfile.open(path, "r:*")
            entries = [(m.name, m) for m in self.archive.getmembers() if m.isfile()]
            self._read = self.archive.extractfile
        for member_name, member in entries:
            parts = member_name.replace("\\", "/").split("/")
            key = "/".join(parts[-2:])
            if key in wanted and wanted[key] not in self.members:
                self.members[wanted[key]] = member

    def open(self, name: str):
        if name not in self.members:
            file = SCAN_FILES[name][0]
            raise ScanError(f"scanned object {name!r}: no {name}/{file} in the archive {self.path}")
        return self._read(self.members[name]), f"{self.path}:{name}/{SCAN_FILES[name][0]}"

    def close(self):
        self.archive.close()


def _open_source(source):
    path = Path(source).expanduser()
    if path.is_dir():
        return _FolderSource(path)
    if path.is_file() and (tarfile.is_tarfile(path) or zipfile.is_zipfile(path)):
        return _ArchiveSource(path)
    if path.is_file():
        raise ScanError(f"--source {path}: not a folder, nor a .tar or .zip archive")
    raise ScanError(f"--source {path} does not exist")


def _download(name: str, dest: Path, url_base: str | None, timeout: float) -> None:
    url = scan_url(name, url_base)
    try:
        with urllib.request.urlopen(url, timeout=timeout) as response:
            _write_verified(name, response, dest, url)
    except ScanError:
        raise
    except (urllib.error.URLError, OSError, ValueError) as err:
        reason = getattr(err, "reason", None) or err
        raise ScanError(f"scanned object {name!r}: could not download {url} ({reason}); " + _hint(name)) from err


def fetch(dest=None, *, source=None, names=None, url_base: str | None = None, timeout: float = 60.0,
          quiet: bool = True) -> list[Path]:
    """Puts the scanned items ``names`` (default: all of :data:`SCAN_FILES`) into ``dest``.

    Args:
        dest: target folder (default ``$SIGLONA_OBJECTS``, else the user cache).
        source: None to download (``url_base``, see :func:`scan_url`), or a local folder / archive of
            the ``obj_set`` layout to copy from.
        quiet: False prints one line per file written to stderr.

    A file already in ``dest`` with the pinned hash is kept; every other one is written atomically
    and verified. Returns the files of ``names`` in ``dest``.

    Raises:
        ScanError: a download failed, a source lacks an item, or a file's hash is not the pinned
            one (the message names the item, the URL or source, and what to do).
    """
    dest = Path(dest).expanduser() if dest else Path(os.environ.get(OBJECTS_ENV_VAR) or cache_dir()).expanduser()
    names = list(SCAN_FILES) if names is None else list(names)
    for name in names:
        _check_name(name)
    src = _open_source(source) if source is not None else None
    out = []
    try:
        for name in names:
            path = dest / name / SCAN_FILES[name][0]
            if not (path.is_file() and _matches(name, path)):
                if src is None:
                    if not quiet:
                        print(f"siglona: downloading scanned object {name} from {scan_url(name, url_base)}",
                              file=sys.stderr)
                    _download(name, dest, url_base, timeout)
                else:
                    stream, origin = src.open(name)
                    with stream:
                        _write_verified(name, stream, dest, origin)
                    if not quiet:
                        print(f"siglona: copied {origin} to {path}", file=sys.stderr)
            out.append(path)
    finally:
        if src is not None:
            src.close()
    return out


# ---------------------------------------------------------------------------- command line
def _status(name: str, folder: Path) -> str:
    path = folder / name / SCAN_FILES[name][0]
    if not path.is_file():
        return "missing"
    return "ok" if _matches(name, path) else "differs from the pinned file"


def main(argv=None) -> int:
    """``fetch`` or ``list`` (see the module docstring); returns the exit status."""
    parser = argparse.ArgumentParser(
        prog="python -m siglona.envs.objects",
        description=f"The {len(SCAN_FILES)} scanned objects of the SigLoMa training set ({SCAN_REPO} at "
                    f"{SCAN_COMMIT[:8]}, MIT licence).")
    sub = parser.add_subparsers(dest="command", required=True)
    f = sub.add_parser("fetch", help="download (or copy from --source) and verify the scanned objects")
    f.add_argument("--dest", help=f"target folder (default ${OBJECTS_ENV_VAR}, else {cache_dir()})")
    f.add_argument("--source", help="a local folder or .tar/.zip archive of the obj_set layout to copy from")
    f.add_argument("--url-base", help=f"download base URL (default ${URL_ENV_VAR}, else {SCAN_URL_BASE})")
    f.add_argument("names", nargs="*", help="items to fetch (default: all)")
    ls = sub.add_parser("list", help="each item, its file and size, and whether a folder holds it")
    ls.add_argument("--dest", help="folder to check (default: the folder siglona reads scanned objects from)")
    args = parser.parse_args(argv)
    if args.command == "fetch":
        try:
            paths = fetch(args.dest, source=args.source, names=args.names or None, url_base=args.url_base,
                          quiet=False)
        except (ScanError, KeyError) as err:
            print(f"error: {err}", file=sys.stderr)
            return 1
        print(f"{len(paths)} scanned objects verified in {paths[0].parents[1] if paths else args.dest}")
        if paths and paths[0].parents[1] != resolve_objects_dir()[0]:
            print(f"siglona reads them from there with {OBJECTS_ENV_VAR}={paths[0].parents[1]} "
                  "(or task.objects.objects_dir=...)")
        return 0
    folder, how = (Path(args.dest).expanduser(), "--dest") if args.dest else resolve_objects_dir()
    print(f"{folder} ({how})")
    for name, (file, digest, size) in SCAN_FILES.items():
        print(f"{name:16s} {file:14s} {size:9d} B  sha256 {digest[:12]}  {_status(name, folder)}")
    return 0
