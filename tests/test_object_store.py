"""Scanned objects: resolution order, fetch into the cache, copy from a folder / tar / zip, hash
checks, the command line. Sources are built in tmp_path from ../shared/objects (the same files as
the pinned commit); URLs are file:// ones, so no test touches the network."""

from __future__ import annotations

import hashlib
import tarfile
import zipfile
from pathlib import Path

import pytest

from siglona.envs import objects as ob
from siglona.envs import scans

SHARED_OBJECTS = Path(__file__).resolve().parents[1].parent / "shared" / "objects"
pytestmark = pytest.mark.skipif(not SHARED_OBJECTS.is_dir(), reason="../shared/objects not present")

SMALL = ["blue_tea_box", "cleanser", "suger_3"]  # collision.obj only, 7-14 kB each
OBJ_SET = "SigLoMa-Code-5a2e601d/SigLoMaGym/obj_set"  # the layout of a GitHub archive of the repo


@pytest.fixture
def isolated(monkeypatch, tmp_path):
    """No $SIGLONA_OBJECTS, no checkout folder, the cache in tmp_path: rule 4 applies."""
    monkeypatch.delenv(scans.OBJECTS_ENV_VAR, raising=False)
    monkeypatch.delenv(scans.URL_ENV_VAR, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setattr(scans, "checkout_objects_dir", lambda: None)
    return tmp_path / "xdg" / "siglona" / "objects"


def _copy_subset(dst: Path, names) -> Path:
    for n in names:
        f = scans.SCAN_FILES[n][0]
        (dst / n).mkdir(parents=True, exist_ok=True)
        (dst / n / f).write_bytes((SHARED_OBJECTS / n / f).read_bytes())
    return dst


def _file_url(folder: Path) -> str:
    return folder.resolve().as_uri()


def test_hash_table_matches_the_shared_files():
    """The table's sha256 and size of every item, recomputed here with hashlib from the files."""
    assert len(scans.SCAN_FILES) == 26
    assert sorted(scans.SCAN_FILES) == sorted(p.name for p in SHARED_OBJECTS.iterdir() if p.is_dir())
    for name, (file, digest, size) in scans.SCAN_FILES.items():
        data = (SHARED_OBJECTS / name / file).read_bytes()
        assert len(data) == size and hashlib.sha256(data).hexdigest() == digest, name
        if file == "collision.obj":
            assert not (SHARED_OBJECTS / name / "visual.ply").exists()
    assert scans.SCAN_COMMIT.startswith("5a2e601d") and len(scans.SCAN_COMMIT) == 40
    assert scans.scan_url("mug") == (f"https://raw.githubusercontent.com/EreYui/SigLoMa-Code/{scans.SCAN_COMMIT}"
                                     "/SigLoMaGym/obj_set/mug/visual.ply")


def test_resolution_order(monkeypatch, tmp_path, isolated):
    assert scans.resolve_objects_dir() == (isolated, "cache")
    monkeypatch.setattr(scans, "checkout_objects_dir", lambda: SHARED_OBJECTS)
    assert scans.resolve_objects_dir() == (SHARED_OBJECTS, "checkout")
    monkeypatch.setenv(scans.OBJECTS_ENV_VAR, str(tmp_path / "env"))
    assert scans.resolve_objects_dir() == (tmp_path / "env", "$SIGLONA_OBJECTS")
    assert scans.resolve_objects_dir(tmp_path / "arg") == (tmp_path / "arg", "objects_dir")
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert scans.cache_dir() == Path.home() / ".cache" / "siglona" / "objects"


def test_checkout_folder_is_found_beside_this_checkout():
    assert scans.checkout_objects_dir().resolve() == SHARED_OBJECTS.resolve()


def test_first_use_fetches_into_the_cache(monkeypatch, tmp_path, isolated):
    """Rule 4: a scanned item missing from the cache is downloaded (here from a file:// mirror),
    verified and then read; a corrupt cached file is replaced on the next use."""
    mirror = _copy_subset(tmp_path / "mirror", ["suger_3"])
    monkeypatch.setenv(scans.URL_ENV_VAR, _file_url(mirror))
    g = ob.make_object("suger_3", num_points=100)
    cached = isolated / "suger_3" / "collision.obj"
    assert cached.read_bytes() == (SHARED_OBJECTS / "suger_3" / "collision.obj").read_bytes()
    ref = ob.load_mesh(SHARED_OBJECTS / "suger_3" / "collision.obj", num_points=100)
    assert (g.extents == ref.extents).all() and g.kind == "scan"
    assert not [p for p in cached.parent.iterdir() if p.name != "collision.obj"]  # no temporary left
    cached.write_bytes(b"# truncated\n")
    assert scans.scan_path("suger_3") == cached
    assert scans.sha256_file(cached) == scans.SCAN_FILES["suger_3"][1]


def test_download_failure_names_object_url_and_remedy(monkeypatch, tmp_path, isolated):
    monkeypatch.setenv(scans.URL_ENV_VAR, _file_url(tmp_path / "nowhere"))
    with pytest.raises(scans.ScanError) as err:
        ob.make_object("mug")
    msg = str(err.value)
    assert "'mug'" in msg and (tmp_path / "nowhere").resolve().as_uri() + "/mug/visual.ply" in msg
    assert "SIGLONA_OBJECTS" in msg and "python -m siglona.envs.objects fetch" in msg
    assert not (isolated / "mug" / "visual.ply").exists()


def test_corrupt_download_is_refused_by_hash(tmp_path):
    mirror = _copy_subset(tmp_path / "mirror", ["cleanser"])
    bad = mirror / "cleanser" / "collision.obj"
    bad.write_bytes(bad.read_bytes().replace(b"v ", b"v  ", 1))
    with pytest.raises(scans.ScanError, match=r"'cleanser'.*mirror/cleanser/collision\.obj has sha256"):
        scans.fetch(tmp_path / "dest", names=["cleanser"], url_base=_file_url(mirror))
    assert not (tmp_path / "dest" / "cleanser" / "collision.obj").exists()
    assert not list((tmp_path / "dest" / "cleanser").iterdir())  # the partial file is gone too


def test_fetch_copies_from_a_folder_and_refuses_a_corrupt_file(tmp_path):
    src = _copy_subset(tmp_path / "src", SMALL + ["plastic_apple"])
    dest = tmp_path / "dest"
    paths = scans.fetch(dest, source=src, names=SMALL + ["plastic_apple"])
    for name, path in zip(SMALL + ["plastic_apple"], paths):
        assert path == dest / name / scans.SCAN_FILES[name][0]
        assert path.read_bytes() == (SHARED_OBJECTS / name / scans.SCAN_FILES[name][0]).read_bytes()
    # a source file with one byte changed: refused, naming the object and the file
    (src / "suger_3" / "collision.obj").write_bytes(b"x" + (src / "suger_3" / "collision.obj").read_bytes()[1:])
    with pytest.raises(scans.ScanError, match=r"scanned object 'suger_3': .*src/suger_3/collision\.obj has sha256"):
        scans.fetch(tmp_path / "dest2", source=src, names=["suger_3"])
    # an item the source lacks
    with pytest.raises(scans.ScanError, match=r"'mug': no mug/visual\.ply in"):
        scans.fetch(tmp_path / "dest3", source=src, names=["mug"])


def test_fetch_all_26_from_a_tar_archive_and_list(tmp_path, capsys):
    """The whole set from a .tar.gz with the GitHub archive's prefix, through the command line."""
    archive = tmp_path / "obj_set.tar.gz"
    with tarfile.open(archive, "w:gz", compresslevel=1) as tar:
        for name, (file, _, _) in scans.SCAN_FILES.items():
            tar.add(SHARED_OBJECTS / name / file, arcname=f"{OBJ_SET}/{name}/{file}")
        tar.add(SHARED_OBJECTS / "blue_cup" / "collision.obj", arcname=f"{OBJ_SET}/blue_cup/collision.obj")
    dest = tmp_path / "dest"
    assert scans.main(["fetch", "--dest", str(dest), "--source", str(archive)]) == 0
    for name, (file, digest, _) in scans.SCAN_FILES.items():
        assert scans.sha256_file(dest / name / file) == digest
    assert not (dest / "blue_cup" / "collision.obj").exists()  # only the table's files
    capsys.readouterr()
    assert scans.main(["list", "--dest", str(dest)]) == 0
    lines = capsys.readouterr().out.splitlines()[1:]
    assert len(lines) == 26 and all(line.endswith(" ok") for line in lines)
    # a second fetch finds every file in place (no source needed, nothing downloaded)
    assert scans.fetch(dest, url_base=_file_url(tmp_path / "nowhere"))[0].is_file()


def test_fetch_from_a_zip_and_the_cli_error(tmp_path, capsys):
    archive = tmp_path / "obj_set.zip"
    with zipfile.ZipFile(archive, "w") as z:
        for name in SMALL:
            file = scans.SCAN_FILES[name][0]
            z.write(SHARED_OBJECTS / name / file, f"obj_set/{name}/{file}")
    dest = tmp_path / "dest"
    assert [p.name for p in scans.fetch(dest, source=archive, names=SMALL)] == ["collision.obj"] * 3
    capsys.readouterr()
    # the command line reports an item missing from the archive as one error line, exit status 1
    assert scans.main(["fetch", "--dest", str(dest), "--source", str(archive), "mug"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "'mug'" in err and "obj_set.zip" in err
    assert scans.main(["list", "--dest", str(dest)]) == 0
    out = capsys.readouterr().out
    assert "mug" in out and "missing" in out
    with pytest.raises(scans.ScanError, match="not a folder, nor a .tar or .zip"):
        scans.fetch(dest, source=SHARED_OBJECTS / "LICENSE", names=SMALL)
    with pytest.raises(KeyError, match="unknown scanned object 'teapot'"):
        scans.fetch(dest, source=archive, names=["teapot"])
