"""``modumorph robots download unimal-100``: install the official benchmark into the cache.

The benchmark is one zip archive, ``unimals_100.zip``, published on Google Drive by the
MetaMorph authors (100 train, 100 test, 1,600 dynamics-variant and 800 kinematics-variant
robots). It is fetched from Drive (with ``gdown`` when the ``download`` extra is installed,
else over plain HTTPS, answering Drive's "file too large to scan" confirmation page), from a
mirror URL, or taken from a local copy (``--from PATH``: the zip, or a folder it was unpacked
into).

The archive's folder names for the variant sets are not documented, so robot folders (a folder
that holds ``xml/`` and ``metadata/``) are looked for anywhere in it: ``train`` and ``test`` by
name, the variant sets by "kinematic"/"dynamic" in their path. Everything is checked before
anything is installed: the zip's integrity, every ``xml/`` file paired with its
``metadata/`` file, every robot loading. The install is one rename of a complete folder, so
an interrupted download, a truncated or corrupt archive or a bad robot leaves the cache as it
was and says what was wrong. The archive's sha256 is recorded in ``install.json``.

An archive cannot blow up (a zip bomb: a few MB that unpack to many GB): a robot file above
:data:`MAX_MEMBER_BYTES`, an archive above :data:`MAX_TOTAL_BYTES` uncompressed or with more
than :data:`MAX_MEMBERS` entries is refused from the zip's directory before anything is read,
and because a directory can lie, the bytes are counted again as they are decompressed, in
chunks straight to disk, stopping at the limit. Memory stays at a chunk whatever the archive.
"""

from __future__ import annotations

import hashlib
import html.parser
import http.client
import json
import os
import re
import shutil
import sys
import tempfile
import time
import urllib.error
import urllib.parse
import urllib.request
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

from modumorph.errors import ModumorphError, RobotFileError
from modumorph.fileio import write_text_atomic
from modumorph.robots.suites import (
    BENCHMARK,
    BENCHMARK_MANIFEST,
    BENCHMARK_SPLITS,
    DOWNLOAD_COMMAND,
    benchmark_manifest,
    benchmark_root,
)

ARCHIVE_NAME = "unimals_100.zip"
DRIVE_FILE_ID = "1LyKYTCevnqWrDle1LTBMlBF58RmCjSzM"
DRIVE_URL = f"https://drive.google.com/uc?export=download&id={DRIVE_FILE_ID}"
MANIFEST_FORMAT = "modumorph-benchmark-install/1"
REQUIRED = ("train", "test")
_CHUNK = 1 << 20
# Real robot files are under 100 kB; the real archive unpacks to a few hundred MB.
MAX_MEMBER_BYTES = 8 << 20
MAX_TOTAL_BYTES = 4 << 30
MAX_MEMBERS = 100_000
MAX_DOWNLOAD_BYTES = 4 << 30
_TIMEOUT_S = 60

Progress = Callable[[int, int | None], None]  # (bytes so far, total or None)


@dataclass
class Installed:
    """What ``install`` did: the folder, robots per split, what the archive lacked."""

    root: Path
    splits: dict[str, int]
    missing: list[str]
    sha256: str | None
    source: str
    already: bool = False  # found installed, nothing done
    notes: list[str] = field(default_factory=list)


# ------------------------------------------------------------------ entry point
def install(
    source: str | None = None,
    *,
    force: bool = False,
    progress: Progress | None = None,
    cache: Path | None = None,
) -> Installed:
    """Install ``unimal-100`` from ``source`` (None = Google Drive) into the cache.

    Already installed and not ``force``: nothing is fetched. The new install replaces an old
    one only once it is complete and checked.
    """
    root = benchmark_root(cache)
    manifest = benchmark_manifest(cache)
    if manifest is not None and not force:
        return Installed(root, dict(manifest.get("splits", {})), list(manifest.get("missing", [])),
                         manifest.get("sha256"), str(manifest.get("source")), already=True)  # fmt: skip
    root.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{BENCHMARK}-", dir=root.parent))
    try:
        archive, digest, label = _fetch(source, work, progress)
        staged = work / "install"
        if archive.is_dir():
            found = _stage_from_folder(archive, staged)
        else:
            found = _stage_from_zip(archive, staged)
        splits = _check(found, staged, str(archive))
        missing = [s for s in BENCHMARK_SPLITS if s not in splits]
        record = {
            "format": MANIFEST_FORMAT,
            "benchmark": BENCHMARK,
            "source": label,
            "sha256": digest,
            "installed": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "splits": splits,
            "missing": missing,
            "archive_folders": {s: found[s].member for s in splits},
        }
        write_text_atomic(staged / BENCHMARK_MANIFEST, json.dumps(record, indent=1) + "\n")
        _swap_in(staged, root)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    notes = []
    if missing:
        notes.append(f"the archive has no {' or '.join(missing)} robots; installed "
                     f"{', '.join(splits)} only")  # fmt: skip
    return Installed(root, splits, missing, digest, label, notes=notes)


def _swap_in(staged: Path, root: Path) -> None:
    """Make ``staged`` the install in one rename; an old install is removed only after."""
    if not root.exists():
        os.replace(staged, root)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{BENCHMARK}-old-", dir=root.parent))
    os.replace(root, old / "x")
    try:
        os.replace(staged, root)
    except OSError:
        os.replace(old / "x", root)  # put the previous install back
        raise
    finally:
        shutil.rmtree(old, ignore_errors=True)


# ------------------------------------------------------------------ fetching
_NO_NETWORK_HINT = (f"without a network, copy {ARCHIVE_NAME} here from elsewhere and run: "
                    f"{DOWNLOAD_COMMAND} --from PATH")  # fmt: skip


def _fetch(source: str | None, work: Path, progress: Progress | None):
    """``(archive path or folder, sha256 or None, source label)``."""
    if source is None:
        dest = work / ARCHIVE_NAME
        _download_drive(dest, progress)
        return dest, _sha256(dest), f"google-drive:{DRIVE_FILE_ID}"
    if re.match(r"^https?://", source):
        dest = work / ARCHIVE_NAME
        _download_url(source, dest, progress)
        return dest, _sha256(dest), source
    path = Path(source).expanduser()
    if path.is_dir():
        return path, None, str(path.resolve())
    if not path.is_file():
        raise ModumorphError(f"{path}: --from: no such archive file or folder")
    return path, _sha256(path), str(path.resolve())


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(_CHUNK), b""):
            digest.update(block)
    return digest.hexdigest()


def _network_error(what: str, exc: BaseException) -> ModumorphError:
    reason = getattr(exc, "reason", None) or exc
    return ModumorphError(f"cannot download {what} ({reason}); {_NO_NETWORK_HINT}")


def _download_url(url: str, dest: Path, progress: Progress | None, opener=None) -> None:
    """Stream ``url`` to ``dest``; a short or broken transfer is an error, never a file."""
    opener = opener or urllib.request.build_opener()
    try:
        with opener.open(_request(url), timeout=_TIMEOUT_S) as resp:
            _stream(resp, dest, url, progress)
    except urllib.error.HTTPError as exc:
        raise ModumorphError(f"cannot download {url} (HTTP {exc.code} {exc.reason}); "
                             f"{_NO_NETWORK_HINT}") from None  # fmt: skip
    except (urllib.error.URLError, OSError, http.client.HTTPException) as exc:
        raise _network_error(url, exc) from None


def _request(url: str) -> urllib.request.Request:
    return urllib.request.Request(url, headers={"User-Agent": "modumorph-download"})


def _stream(resp, dest: Path, what: str, progress: Progress | None) -> None:
    total = resp.headers.get("Content-Length")
    total = int(total) if total and total.isdigit() else None
    done = 0
    try:
        with dest.open("wb") as fh:
            while True:
                block = resp.read(_CHUNK)
                if not block:
                    break
                fh.write(block)
                done += len(block)
                if done > MAX_DOWNLOAD_BYTES:
                    raise LimitExceeded(f"more than {MAX_DOWNLOAD_BYTES:,} bytes")
                if progress is not None:
                    progress(done, total)
    except LimitExceeded:
        dest.unlink(missing_ok=True)
        raise ModumorphError(f"{what}: more than {_size(MAX_DOWNLOAD_BYTES)}, far more than the "
                             "benchmark archive; nothing was installed") from None  # fmt: skip
    except (OSError, http.client.HTTPException) as exc:
        dest.unlink(missing_ok=True)
        got = f"after {done:,} of {total:,} bytes" if total else f"after {done:,} bytes"
        raise ModumorphError(f"{what}: download interrupted {got} ({exc or type(exc).__name__});"
                             " nothing was installed; run the command again") from None  # fmt: skip
    if total is not None and done != total:
        dest.unlink(missing_ok=True)
        raise ModumorphError(f"{what}: download interrupted after {done:,} of {total:,} bytes; "
                             "nothing was installed; run the command again")  # fmt: skip
    if done == 0:
        raise ModumorphError(f"{what}: the server sent an empty file")


def _download_drive(dest: Path, progress: Progress | None) -> None:
    """The official archive from Google Drive: ``gdown`` if installed, else plain HTTPS."""
    try:
        import gdown  # the optional 'download' extra, as the benchmark's own README uses
    except ImportError:
        gdown = None
    if gdown is not None:
        try:
            out = gdown.download(id=DRIVE_FILE_ID, output=str(dest), quiet=progress is None)
        except Exception as exc:  # gdown raises its own exception types for every failure
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ModumorphError(f"cannot download {ARCHIVE_NAME} with gdown ({first}); "
                                 f"{_NO_NETWORK_HINT}") from None  # fmt: skip
        if not out or not dest.is_file():
            raise ModumorphError(f"cannot download {ARCHIVE_NAME} with gdown; {_NO_NETWORK_HINT}")
        return
    _download_drive_http(DRIVE_URL, dest, progress)


def _download_drive_http(url: str, dest: Path, progress: Progress | None) -> None:
    """Drive serves large files behind an HTML page ("can't scan this file for viruses")
    whose form, submitted, starts the download; older pages put a ``confirm`` token in a link
    or a ``download_warning`` cookie. Up to three pages are followed."""
    import http.cookiejar

    jar = http.cookiejar.CookieJar()
    opener = urllib.request.build_opener(urllib.request.HTTPCookieProcessor(jar))
    for _ in range(3):
        try:
            resp = opener.open(_request(url), timeout=_TIMEOUT_S)
        except urllib.error.HTTPError as exc:
            raise ModumorphError(f"cannot download {ARCHIVE_NAME} from Google Drive (HTTP "
                                 f"{exc.code} {exc.reason}); {_NO_NETWORK_HINT}") from None  # fmt: skip
        except (urllib.error.URLError, OSError, http.client.HTTPException) as exc:
            raise _network_error(f"{ARCHIVE_NAME} from Google Drive", exc) from None
        with resp:
            if "text/html" not in resp.headers.get("Content-Type", ""):
                _stream(resp, dest, f"{ARCHIVE_NAME} from Google Drive", progress)
                return
            page = resp.read(2_000_000).decode("utf-8", "replace")
        url = drive_confirm_url(page, url, {c.name: c.value for c in jar})
        if url is None:
            break
    raise ModumorphError(
        f"Google Drive did not serve {ARCHIVE_NAME} (its page had no download link: quota "
        f"exceeded or access denied?); download it in a browser and run: "
        f"{DOWNLOAD_COMMAND} --from PATH"
    )


class _FormParser(html.parser.HTMLParser):
    def __init__(self):
        super().__init__()
        self.action: str | None = None
        self.fields: dict[str, str] = {}
        self._in_form = False

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "form" and (a.get("id") == "download-form" or "download" in a.get("action", "")):
            self.action, self._in_form = a.get("action"), True
        elif tag == "input" and self._in_form and a.get("name"):
            self.fields[a["name"]] = a.get("value") or ""

    def handle_endtag(self, tag):
        if tag == "form":
            self._in_form = False


def drive_confirm_url(page: str, url: str, cookies: dict[str, str]) -> str | None:
    """The URL that confirms a Drive download from its warning ``page``, or None."""
    form = _FormParser()
    form.feed(page)
    if form.action:
        action = urllib.parse.urljoin(url, form.action)
        return f"{action}?{urllib.parse.urlencode(form.fields)}" if form.fields else action
    match = re.search(r"confirm=([0-9A-Za-z_-]+)", page)
    token = match.group(1) if match else None
    token = token or next((v for k, v in cookies.items() if k.startswith("download_warning")), None)
    if token is None:
        return None
    parts = urllib.parse.urlsplit(url)
    query = dict(urllib.parse.parse_qsl(parts.query))
    query["confirm"] = token
    return urllib.parse.urlunsplit(parts._replace(query=urllib.parse.urlencode(query)))


# ------------------------------------------------------------------ finding the robots
@dataclass
class _Folder:
    """One robot folder of the archive: where it is, and its files by robot name."""

    member: str  # folder path inside the archive (or the source folder)
    xml: dict[str, str] = field(default_factory=dict)  # robot -> archive member / file
    metadata: dict[str, str] = field(default_factory=dict)


def _skipped(parts: tuple[str, ...]) -> bool:
    """macOS archive junk (``__MACOSX/``, ``._x`` AppleDouble files) and hidden files."""
    return any(p == "__MACOSX" or p.startswith(".") for p in parts)


def split_of(folder: str) -> str | None:
    """The benchmark split a robot folder holds, from its path in the archive.

    The variant sets are looked for first, so that a layout like ``dynamics/train/`` (the
    variants of the train robots) counts as dynamics, not as a second train folder.
    """
    parts = [p.lower() for p in PurePosixPath(folder).parts]
    text = "/".join(parts)
    if "kinematic" in text:
        return "kinematics"
    if "dynamic" in text:
        return "dynamics"
    if parts and parts[-1] in REQUIRED:
        return parts[-1]
    return None


def find_robot_folders(names: list[str], where: str) -> dict[str, _Folder]:
    """Robot folders among archive member ``names`` (posix paths), by split.

    ``train`` and ``test`` must each be one folder; a variant set may be spread over several
    (merged, robot names must not repeat). Every ``xml/`` file needs its ``metadata/`` file.
    """
    folders: dict[str, _Folder] = {}
    for name in names:
        path = PurePosixPath(name)
        if name.endswith("/") or len(path.parts) < 2 or _skipped(path.parts):
            continue
        kind, stem = path.parts[-2], path.name
        if kind == "xml" and stem.endswith(".xml"):
            folder = str(path.parent.parent)
            folders.setdefault(folder, _Folder(folder)).xml[stem[:-4]] = name
        elif kind == "metadata" and stem.endswith(".json"):
            folder = str(path.parent.parent)
            folders.setdefault(folder, _Folder(folder)).metadata[stem[:-5]] = name
    by_split: dict[str, _Folder] = {}
    for folder in sorted(folders):
        found = folders[folder]
        split = split_of(folder)
        if not found.xml or split is None:
            continue  # a metadata/ folder alone, or a folder of no split, is not installed
        unpaired = sorted(set(found.xml) - set(found.metadata))
        if unpaired:
            raise RobotFileError(f"{where}:{found.xml[unpaired[0]]}",
                                 f"no metadata file {folder}/metadata/{unpaired[0]}.json "
                                 f"({len(unpaired)} robot(s) of {folder}/ without one); "
                                 "nothing was installed")  # fmt: skip
        if split not in by_split:
            by_split[split] = found
            continue
        if split in REQUIRED:
            raise ModumorphError(f"{where}: two robot folders for {split}: "
                                 f"{by_split[split].member}/ and {folder}/")  # fmt: skip
        merged = by_split[split]
        twice = sorted(set(merged.xml) & set(found.xml))
        if twice:
            raise ModumorphError(f"{where}: robot {twice[0]} is in two {split} folders "
                                 f"({merged.member} and {folder})")  # fmt: skip
        merged.member += f", {folder}"
        merged.xml.update(found.xml)
        merged.metadata.update(found.metadata)
    for split in REQUIRED:
        if split not in by_split:
            raise ModumorphError(f"{where}: no {split} robots (no folder named {split} holding "
                                 "xml/ and metadata/); is this the Unimal-100 archive?")  # fmt: skip
    return by_split


def _stage(found: dict[str, _Folder], staged: Path, write) -> dict[str, _Folder]:
    """Lay the found robot folders out as ``staged/<split>/{xml,metadata}``; ``write(member,
    dest)`` copies one archive or folder member. A metadata file without a robot is left
    out."""
    for split, folder in found.items():
        for kind, files in (("xml", folder.xml), ("metadata", folder.metadata)):
            out_dir = staged / split / kind
            out_dir.mkdir(parents=True, exist_ok=True)
            suffix = ".xml" if kind == "xml" else ".json"
            for robot, member in files.items():
                if robot in folder.xml:
                    write(member, out_dir / f"{robot}{suffix}")
    return found


class LimitExceeded(ModumorphError):
    """A stream went past its byte limit (:func:`copy_limited`)."""


_ROBOT_LIMIT = "for a robot file (real ones are under 100 kB)"
_TOTAL_LIMIT = "for the whole archive unpacked"


def _size(nbytes: int) -> str:
    return f"{nbytes / 2**30:g} GB" if nbytes >= 2**30 else f"{nbytes / 2**20:g} MB"


def _too_large(where: str, member: str, size: str, limit: int, what: str) -> ModumorphError:
    return ModumorphError(f"{where}:{member}: {size} uncompressed, more than the "
                          f"{_size(limit)} allowed {what}; nothing was installed")  # fmt: skip


def check_sizes(where: str, sizes: list[tuple[str, int]], robots: set[str]) -> None:
    """Refuse, from the declared ``(member, size)`` list, an archive that would unpack too
    large: more than :data:`MAX_MEMBERS` entries, a robot file (a member in ``robots``)
    above :data:`MAX_MEMBER_BYTES`, or all members together above :data:`MAX_TOTAL_BYTES`."""
    if len(sizes) > MAX_MEMBERS:
        raise ModumorphError(f"{where}: {len(sizes):,} entries, more than the {MAX_MEMBERS:,} "
                             "allowed (the benchmark has a few thousand); nothing was installed")  # fmt: skip
    total = 0
    for member, size in sizes:
        if member in robots and size > MAX_MEMBER_BYTES:
            raise _too_large(where, member, f"{size:,} bytes", MAX_MEMBER_BYTES, _ROBOT_LIMIT)
        total += size
        if total > MAX_TOTAL_BYTES:
            raise _too_large(where, member, f"{total:,} bytes with the members before it",
                             MAX_TOTAL_BYTES, _TOTAL_LIMIT)  # fmt: skip


def copy_limited(src, dest: Path, limit: int) -> int:
    """Copy the stream ``src`` to ``dest`` a chunk at a time and return the bytes copied;
    past ``limit`` bytes stop at once, remove ``dest`` and raise :class:`LimitExceeded`."""
    done = 0
    try:
        with dest.open("wb") as out:
            while block := src.read(min(_CHUNK, limit + 1 - done)):
                done += len(block)
                if done > limit:
                    raise LimitExceeded(f"more than {limit:,} bytes")
                out.write(block)
    except BaseException:
        dest.unlink(missing_ok=True)
        raise
    return done


def _robot_members(found: dict[str, _Folder]) -> set[str]:
    return {m for f in found.values() for m in (*f.xml.values(), *f.metadata.values())}


def _stage_from_zip(archive: Path, staged: Path) -> dict[str, _Folder]:
    try:
        zf = zipfile.ZipFile(archive)
    except (zipfile.BadZipFile, OSError) as exc:
        raise ModumorphError(f"{archive}: not a readable zip archive, or a truncated one ({exc});"
                             " nothing was installed") from None  # fmt: skip
    where, left = str(archive), [MAX_TOTAL_BYTES]

    def write(member: str, dest: Path) -> None:
        """One member, counted as it is decompressed: the directory's sizes may lie."""
        limit = min(MAX_MEMBER_BYTES, left[0])
        try:
            with zf.open(member) as src:  # checks the member's CRC at its end
                left[0] -= copy_limited(src, dest, limit)
        except LimitExceeded:
            whole = limit < MAX_MEMBER_BYTES
            raise _too_large(where, member, "more data than the directory says",
                             MAX_TOTAL_BYTES if whole else MAX_MEMBER_BYTES,
                             _TOTAL_LIMIT if whole else _ROBOT_LIMIT) from None  # fmt: skip
        except (zipfile.BadZipFile, OSError, EOFError, zlib.error) as exc:
            raise ModumorphError(f"{where}:{member}: corrupt archive member "
                                 f"({exc}); nothing was installed") from None  # fmt: skip

    with zf:
        infos = zf.infolist()
        sizes = [(i.filename, i.file_size) for i in infos]
        check_sizes(where, sizes[: MAX_MEMBERS + 1], set())  # the entry count, first
        found = find_robot_folders([i.filename for i in infos], where)
        check_sizes(where, sizes, _robot_members(found))
        return _stage(found, staged, write)


def _stage_from_folder(source: Path, staged: Path) -> dict[str, _Folder]:
    names = [p.relative_to(source).as_posix() for p in sorted(source.rglob("*")) if p.is_file()]
    found = find_robot_folders(names, str(source))
    robots = _robot_members(found)
    check_sizes(str(source), [(n, (source / n).stat().st_size) for n in names if n in robots],
                robots)  # fmt: skip

    def write(member: str, dest: Path) -> None:
        with (source / member).open("rb") as src:
            try:
                copy_limited(src, dest, MAX_MEMBER_BYTES)
            except LimitExceeded:  # it grew since it was listed
                raise _too_large(str(source), member, "more data than listed",
                                 MAX_MEMBER_BYTES, _ROBOT_LIMIT) from None  # fmt: skip

    return _stage(found, staged, write)


def _check(found: dict[str, _Folder], staged: Path, where: str) -> dict[str, int]:
    """Every staged robot must load (with its metadata); errors name the archive member."""
    from modumorph.robots.morphology import load_morphology

    splits = {}
    for split in BENCHMARK_SPLITS:
        if split not in found:
            continue
        folder = found[split]
        for robot in sorted(folder.xml):
            try:
                load_morphology(staged / split / "xml" / f"{robot}.xml", require_metadata=True)
            except RobotFileError as exc:
                member = folder.metadata[robot] if exc.path.suffix == ".json" else folder.xml[robot]
                raise ModumorphError(f"{where}:{member}: {exc.problem}; nothing was installed"
                                     ) from None  # fmt: skip
        splits[split] = len(folder.xml)
    return splits


# ------------------------------------------------------------------ progress on a terminal
class ProgressPrinter:
    """``downloading unimals_100.zip: 12.3 of 45.6 MB (27 %)`` on stderr: redrawn in place on
    a terminal (at most 5 times a second), one line per 10 % (or 50 MB) in a log."""

    def __init__(self, label: str, stream=None):
        self.label, self.stream = label, stream or sys.stderr
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._last = 0.0
        self._step = -1
        self._shown = False

    def __call__(self, done: int, total: int | None) -> None:
        if self._tty:
            now = time.monotonic()
            if now - self._last < 0.2 and done != total:
                return
            self._last = now
        else:
            step = 10 * done // total if total else done // 50_000_000
            if step == self._step:
                return
            self._step = step
        mb = done / 1e6
        text = (f"{self.label}: {mb:.1f} of {total / 1e6:.1f} MB ({100 * done / total:.0f} %)"
                if total else f"{self.label}: {mb:.1f} MB")  # fmt: skip
        print(text, end="\r" if self._tty else "\n", file=self.stream, flush=True)
        self._shown = True

    def close(self) -> None:
        if self._shown and self._tty:
            print(file=self.stream)
