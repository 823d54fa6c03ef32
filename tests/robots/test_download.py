"""``robots download unimal-100``: offline, from archives built here in the official layout.

The archives are made from ``../shared/unimals_100`` (skipped with a reason when absent); the
variant sets are fabricated by copying a few robots under variant names. Every test points
``MODUMORPH_CACHE`` at a temporary folder.
"""

from __future__ import annotations

import http.server
import io
import json
import shutil
import struct
import threading
import time
import tracemalloc
import zipfile
from contextlib import contextmanager
from pathlib import Path

import pytest

from modumorph.errors import ModumorphError
from modumorph.robots import download
from modumorph.robots.download import (
    LimitExceeded,
    copy_limited,
    drive_confirm_url,
    install,
    split_of,
)
from modumorph.robots.suites import (
    held_out_split,
    open_recorded_suite,
    resolve_robot,
    resolve_suite,
    suite_label,
    variants_label,
)
from tests.conftest import UNIMALS, shared_suite


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch) -> Path:
    monkeypatch.setenv("MODUMORPH_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


def make_archive(
    out: Path,
    *,
    limit: int | None = None,
    variants: bool = True,
    drop_metadata: str | None = None,
    junk: bool = True,
) -> Path:
    """``unimals_100.zip`` in the official layout: ``unimals_100/{train,test,...}/{xml,metadata}``."""
    splits = {s: sorted((shared_suite(s) / "xml").glob("*.xml"))[:limit] for s in ("train", "test")}
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as zf:
        for split, paths in splits.items():
            for p in paths:
                zf.write(p, f"unimals_100/{split}/xml/{p.name}")
                meta = UNIMALS / split / "metadata" / f"{p.stem}.json"
                if p.stem != drop_metadata:
                    zf.write(meta, f"unimals_100/{split}/metadata/{p.stem}.json")
        if variants:
            for p in splits["train"][:2]:
                meta = UNIMALS / "train" / "metadata" / f"{p.stem}.json"
                for group, param in (("kinematics", "limb_params"), ("dynamics", "damping")):
                    for k in range(2):
                        name = f"{p.stem}_{param}_{k}"
                        zf.write(p, f"unimals_100/{group}/xml/{name}.xml")
                        zf.write(meta, f"unimals_100/{group}/metadata/{name}.json")
        if junk:  # what macOS zips carry, and a folder of no split
            zf.writestr("__MACOSX/unimals_100/train/xml/._x.xml", b"\x00\x05")
            zf.writestr("unimals_100/train/unimal_init/x.pkl", b"not read")
    return out


@pytest.fixture(scope="module")
def full_archive(tmp_path_factory) -> Path:
    return make_archive(tmp_path_factory.mktemp("zip") / "unimals_100.zip")


def test_install_by_path_gives_the_named_suites(full_archive, cache):
    done = install(str(full_archive))
    assert done.root == cache / "unimal-100" and not done.missing and not done.already
    n_train = len(list((UNIMALS / "train" / "xml").glob("*.xml")))
    n_test = len(list((UNIMALS / "test" / "xml").glob("*.xml")))
    assert done.splits == {"train": n_train, "test": n_test, "kinematics": 4, "dynamics": 4}
    record = json.loads((done.root / "install.json").read_text())
    import hashlib

    assert record["sha256"] == hashlib.sha256(full_archive.read_bytes()).hexdigest()
    assert record["archive_folders"]["train"] == "unimals_100/train"
    train = resolve_suite("unimal-100/train")
    assert train.root == done.root / "train" and len(train) == n_train
    assert list(train.names) == sorted(p.stem for p in (UNIMALS / "train" / "xml").glob("*.xml"))
    assert len(resolve_suite("unimal-100/test")) == n_test
    assert resolve_suite("unimal-100/dynamics").names[0].endswith("_damping_0")
    first = train.names[0]
    assert resolve_robot(f"unimal-100/train/{first}") == train.xml_path(first)
    with pytest.raises(ModumorphError, match="a suite of .* robots; name one robot, e.g. unimal"):
        resolve_robot("unimal-100/train")
    with pytest.raises(ModumorphError, match="no robot 'nobody' in unimal-100/test"):
        resolve_robot("unimal-100/test/nobody")
    # Installed copies are the files of the archive, byte for byte.
    assert (
        train.xml_path(first).read_bytes()
        == (UNIMALS / "train" / "xml" / f"{first}.xml").read_bytes()
    )
    assert not (done.root / "train" / "unimal_init").exists()
    assert install(str(full_archive)).already  # a second call fetches nothing
    assert [p.name for p in cache.iterdir()] == ["unimal-100"]  # no temporary folder left


def test_records_name_installed_suites_so_they_read_back_on_any_machine(tmp_path, cache):
    assert open_recorded_suite("unimal-100/test") is None  # not installed: no suite, no error
    done = install(str(make_archive(tmp_path / "u.zip", limit=3)))
    assert suite_label(done.root / "test") == "unimal-100/test"
    assert suite_label(str(done.root / "train" / ".." / "train")) == "unimal-100/train"
    assert suite_label("unimal-100/train") == "unimal-100/train"  # a name stays a name
    assert variants_label(done.root) == "unimal-100"
    back = open_recorded_suite("unimal-100/test")
    assert back is not None and back.root == done.root / "test" and len(back) == 3
    # A folder of no installed suite is named by its absolute path; a gone one reads as None.
    mine = shutil.copytree(done.root / "test", tmp_path / "mine")
    assert suite_label(mine) == str(mine.resolve())
    assert open_recorded_suite(str(mine)).names == back.names
    assert open_recorded_suite(str(tmp_path / "gone")) is None
    assert variants_label(tmp_path) == str(tmp_path.resolve())


def test_archive_without_variants_installs_train_and_test_and_says_so(tmp_path):
    done = install(str(make_archive(tmp_path / "a.zip", limit=2, variants=False)))
    assert set(done.splits) == {"train", "test"}
    assert done.missing == ["kinematics", "dynamics"]
    assert "no kinematics or dynamics robots" in done.notes[0]
    with pytest.raises(ModumorphError, match="the installed archive had no kinematics robots"):
        resolve_suite("unimal-100/kinematics")


@contextmanager
def serve(folder: Path, truncate_to: int | None = None):
    """A local HTTP server on 127.0.0.1 for ``folder``; with ``truncate_to`` it announces the
    full size but closes the connection after that many bytes (an interrupted download)."""

    class Handler(http.server.SimpleHTTPRequestHandler):
        def __init__(self, *a, **kw):
            super().__init__(*a, directory=str(folder), **kw)

        def log_message(self, *a):
            pass

        def copyfile(self, source, outputfile):
            if truncate_to is None:
                return super().copyfile(source, outputfile)
            outputfile.write(source.read(truncate_to))
            self.close_connection = True

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    server.timeout = 10
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=10)


def test_install_from_a_local_http_mirror(tmp_path, cache):
    archive = make_archive(tmp_path / "unimals_100.zip", limit=3)
    seen = []
    with serve(tmp_path) as url:
        done = install(f"{url}/unimals_100.zip", progress=lambda d, t: seen.append((d, t)))
    assert done.splits["train"] == 3 and done.splits["test"] == 3
    assert seen and seen[-1] == (archive.stat().st_size, archive.stat().st_size)
    assert json.loads((done.root / "install.json").read_text())["source"].endswith(".zip")


def _nothing_installed(cache: Path) -> bool:
    return not cache.exists() or not any(cache.iterdir())


def test_interrupted_download_installs_nothing(tmp_path, cache):
    archive = make_archive(tmp_path / "unimals_100.zip", limit=3)
    with serve(tmp_path, truncate_to=archive.stat().st_size // 2) as url:
        with pytest.raises(ModumorphError, match="download interrupted after .* of .* bytes"):
            install(f"{url}/unimals_100.zip")
    assert _nothing_installed(cache)


def test_truncated_archive_installs_nothing(tmp_path, cache):
    archive = make_archive(tmp_path / "unimals_100.zip", limit=3)
    cut = tmp_path / "cut.zip"
    cut.write_bytes(archive.read_bytes()[: archive.stat().st_size * 2 // 3])
    with pytest.raises(ModumorphError, match="truncated") as exc:
        install(str(cut))
    assert str(cut) in str(exc.value) and "\n" not in str(exc.value)
    assert _nothing_installed(cache)


def test_corrupt_member_installs_nothing(tmp_path, cache):
    archive = make_archive(tmp_path / "unimals_100.zip", limit=3, variants=False, junk=False)
    data = bytearray(archive.read_bytes())
    with zipfile.ZipFile(archive) as zf:
        info = zf.getinfo(zf.namelist()[0])
    start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    data[start + 10 : start + 20] = b"\xff" * 10  # inside the compressed bytes
    (tmp_path / "bad.zip").write_bytes(bytes(data))
    with pytest.raises(ModumorphError, match="corrupt archive member"):
        install(str(tmp_path / "bad.zip"))
    assert _nothing_installed(cache)


def test_missing_metadata_file_installs_nothing(tmp_path, cache):
    victim = sorted((shared_suite("test") / "xml").glob("*.xml"))[1].stem
    bad = make_archive(tmp_path / "a.zip", limit=3, drop_metadata=victim)
    with pytest.raises(ModumorphError) as exc:
        install(str(bad))
    message = str(exc.value)
    assert f"unimals_100/test/xml/{victim}.xml" in message and "no metadata file" in message
    assert _nothing_installed(cache)


def test_a_robot_that_does_not_load_installs_nothing(tmp_path, cache):
    archive = make_archive(tmp_path / "a.zip", limit=2, variants=False, junk=False)
    with zipfile.ZipFile(archive, "a") as zf:
        zf.writestr("unimals_100/train/xml/broken.xml", "<mujoco><worldbody>")
        zf.writestr("unimals_100/train/metadata/broken.json", "{}")
    with pytest.raises(ModumorphError, match=r"unimals_100/train/xml/broken.xml: malformed MJCF"):
        install(str(archive))
    assert _nothing_installed(cache)  # nor the good robots of the same archive


# -- archives that would blow up -----------------------------------------------------------------


def add_blank_robot(archive: Path, nbytes: int) -> str:
    """Append a robot (metadata copied from a real one) whose xml is ``nbytes`` of blanks:
    a few kB compressed. Returns the xml member's name."""
    meta = sorted((UNIMALS / "train" / "metadata").glob("*.json"))[0]
    member = "unimals_100/train/xml/zz-bomb.xml"
    with zipfile.ZipFile(archive, "a", zipfile.ZIP_DEFLATED) as zf:
        zf.write(meta, "unimals_100/train/metadata/zz-bomb.json")
        with zf.open(member, "w") as fh:
            block = b" " * (1 << 20)
            for _ in range(nbytes >> 20):
                fh.write(block)
    return member


def lie_about_size(archive: Path, member: str, declared: int) -> None:
    """Patch the uncompressed size of ``member`` in its local header and in the central
    directory: the zip's directory then says ``declared`` bytes."""
    data = bytearray(archive.read_bytes())
    with zipfile.ZipFile(archive) as zf:
        info = zf.getinfo(member)
    struct.pack_into("<I", data, info.header_offset + 22, declared)
    entry = data.find(b"PK\x01\x02")  # the central directory's first entry
    while data[entry + 46 : entry + 46 + len(member)] != member.encode():
        entry = data.find(b"PK\x01\x02", entry + 4)
    struct.pack_into("<I", data, entry + 24, declared)
    archive.write_bytes(bytes(data))
    with zipfile.ZipFile(archive) as zf:
        assert zf.getinfo(member).file_size == declared


def refused(source: str, *fragments: str) -> tuple[float, int]:
    """Install ``source``, which must fail in one line with ``fragments``; returns (seconds,
    the peak of Python's allocations in bytes: zlib's output buffers are among them)."""
    tracemalloc.start()
    start = time.monotonic()
    try:
        with pytest.raises(ModumorphError) as exc:
            install(source)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    message = str(exc.value)
    assert "\n" not in message and message.endswith("nothing was installed"), message
    for fragment in fragments:
        assert fragment in message, (fragment, message)
    return time.monotonic() - start, peak


def test_a_robot_file_too_large_is_refused_from_the_zip_directory(tmp_path, cache):
    archive = make_archive(tmp_path / "bomb.zip", limit=2, variants=False)
    member = add_blank_robot(archive, 64 << 20)
    assert archive.stat().st_size < 1 << 20
    seconds, peak = refused(str(archive), f"{archive}:{member}: 67,108,864 bytes uncompressed",
                            "more than the 8 MB allowed for a robot file")  # fmt: skip
    assert seconds < 10 and peak < 16 << 20
    assert _nothing_installed(cache)


@pytest.mark.parametrize("declared", [1000, 5 << 20], ids=["1kB", "5MB"])
def test_a_zip_directory_that_lies_about_a_size_is_caught_while_unpacking(
    tmp_path, cache, declared
):
    """The directory says the 64 MB member is small: it is read a chunk at a time and no
    further than the directory says, and its checksum then fails."""
    archive = make_archive(tmp_path / "liar.zip", limit=2, variants=False)
    member = add_blank_robot(archive, 64 << 20)
    lie_about_size(archive, member, declared)
    seconds, peak = refused(str(archive), f"{archive}:{member}: corrupt archive member")
    assert seconds < 10 and peak < 16 << 20
    assert _nothing_installed(cache)


def test_an_archive_too_large_unpacked_or_with_too_many_entries_is_refused(
    tmp_path, cache, monkeypatch
):
    archive = make_archive(tmp_path / "a.zip", limit=3, variants=False)
    with zipfile.ZipFile(archive) as zf:
        total, entries = sum(i.file_size for i in zf.infolist()), len(zf.infolist())
    monkeypatch.setattr(download, "MAX_TOTAL_BYTES", total - 1)
    refused(str(archive), "uncompressed, more than the", "allowed for the whole archive unpacked")
    monkeypatch.setattr(download, "MAX_TOTAL_BYTES", total)
    monkeypatch.setattr(download, "MAX_MEMBERS", entries - 1)
    refused(str(archive), f"{archive}: {entries:,} entries, more than the {entries - 1:,} allowed")
    assert _nothing_installed(cache)


def test_a_large_file_in_an_unpacked_folder_is_refused_before_it_is_read(tmp_path, cache):
    src = tmp_path / "unpacked"
    with zipfile.ZipFile(make_archive(tmp_path / "a.zip", limit=2, variants=False)) as zf:
        zf.extractall(src)
    big = next((src / "unimals_100" / "test" / "xml").glob("*.xml"))
    with big.open("r+b") as fh:
        fh.truncate(1 << 30)  # sparse: 1 GB that takes no disk
    refused(str(src), f"unimals_100/test/xml/{big.name}: 1,073,741,824 bytes uncompressed")
    assert _nothing_installed(cache)


def test_copying_stops_at_the_limit_and_leaves_no_file(tmp_path):
    class Endless(io.RawIOBase):
        read_bytes = 0

        def read(self, n=-1):
            self.read_bytes += n
            return b"x" * n

    src, dest = Endless(), tmp_path / "out"
    with pytest.raises(LimitExceeded, match="more than 3,000,000 bytes"):
        copy_limited(src, dest, 3_000_000)
    assert not dest.exists() and src.read_bytes == 3_000_001
    assert copy_limited(io.BytesIO(b"y" * 3_000_000), dest, 3_000_000) == 3_000_000


def test_failed_reinstall_keeps_the_previous_install(tmp_path, cache):
    install(str(make_archive(tmp_path / "good.zip", limit=2, variants=False)))
    cut = tmp_path / "cut.zip"
    cut.write_bytes((tmp_path / "good.zip").read_bytes()[:100])
    with pytest.raises(ModumorphError, match="truncated"):
        install(str(cut), force=True)
    assert len(resolve_suite("unimal-100/train")) == 2
    assert sorted(p.name for p in cache.iterdir()) == ["unimal-100"]


def test_an_unpacked_folder_installs_like_the_zip(tmp_path):
    src = tmp_path / "unpacked"
    with zipfile.ZipFile(make_archive(tmp_path / "a.zip", limit=2)) as zf:
        zf.extractall(src)
    done = install(str(src))
    assert done.splits == {"train": 2, "test": 2, "kinematics": 4, "dynamics": 4}
    assert done.sha256 is None


def test_no_network_fails_in_one_line_naming_from(tmp_path):
    with serve(tmp_path) as url:
        pass  # the server is gone: nothing listens on that port any more
    with pytest.raises(ModumorphError) as exc:
        install(f"{url}/unimals_100.zip")
    message = str(exc.value)
    assert "cannot download" in message and "--from PATH" in message and "\n" not in message


def test_not_downloaded_named_suite_names_the_download_command():
    for spec in ("unimal-100/train", "unimal-100/test", "unimal-100/dynamics"):
        with pytest.raises(ModumorphError, match="modumorph robots download unimal-100") as exc:
            resolve_suite(spec)
        assert "\n" not in str(exc.value)
    with pytest.raises(ModumorphError, match="name one of unimal-100/train"):
        resolve_suite("unimal-100/validation")
    with pytest.raises(ModumorphError, match="robot directory does not exist"):
        resolve_suite("./unimal-100/train")  # a folder, not the name


def test_held_out_split_named_suites():
    assert held_out_split("unimal-100/train") == "unimal-100/test"
    assert held_out_split("unimal-100/kinematics") == "unimal-100/test"
    assert held_out_split("default") == held_out_split(None) == "default:test"
    assert held_out_split("default:train") == "default:test"
    assert held_out_split("runs/robots/train") is None


def test_folders_are_classified_by_name_and_variant_words():
    assert split_of("unimals_100/train") == "train"
    assert split_of("x/unimals_100/test") == "test"
    assert split_of("unimals_100/kinematics") == "kinematics"
    assert split_of("unimals_100/Dynamic_variants/train") == "dynamics"
    assert split_of("unimals_100/unimal_init") is None


def test_drive_confirmation_page_is_followed():
    page = (
        '<html><form id="download-form" action="https://drive.usercontent.google.com/download"'
        ' method="get"><input type="hidden" name="id" value="ABC"><input type="hidden" '
        'name="export" value="download"><input type="hidden" name="confirm" value="t">'
        '<input type="hidden" name="uuid" value="u-1"></form></html>'
    )
    url = drive_confirm_url(page, "https://drive.google.com/uc?export=download&id=ABC", {})
    assert url == (
        "https://drive.usercontent.google.com/download?id=ABC&export=download&confirm=t&uuid=u-1"
    )
    old = '<a href="/uc?export=download&amp;confirm=Xy_9&amp;id=ABC">Download anyway</a>'
    url = drive_confirm_url(old, "https://drive.google.com/uc?export=download&id=ABC", {})
    assert "confirm=Xy_9" in url and "id=ABC" in url
    assert drive_confirm_url("<html>quota exceeded</html>", "https://x/uc?id=A", {}) is None


def test_official_variants_open_by_name_grouped_by_parameter(tmp_path):
    from modumorph.evaluation.variants import open_variants

    install(str(make_archive(tmp_path / "a.zip", limit=2)))
    variants = open_variants("unimal-100")
    assert variants.root == resolve_suite("unimal-100/train").root.parent
    originals = list(resolve_suite("unimal-100/train").names)
    assert variants.originals == originals
    params = {name: info[1] for name, info in variants.info.items()}
    assert sorted(set(params.values())) == ["damping", "limb_params"]
    assert params[f"{originals[0]}_damping_1"] == "damping"


def test_variants_by_name_need_the_download(tmp_path):
    from modumorph.evaluation.variants import open_variants

    with pytest.raises(ModumorphError, match="modumorph robots download unimal-100"):
        open_variants("unimal-100")
    install(str(make_archive(tmp_path / "a.zip", limit=1, variants=False)))
    with pytest.raises(ModumorphError, match="the installed archive had no kinematics robots"
                       r".*; install an archive that has them with: modumorph robots download "
                       "unimal-100 --from PATH_OR_URL$"):  # fmt: skip
        open_variants("unimal-100")
