"""tools/device/pack.py: checkpoints into tars that each stay under the returned-file limit."""

import importlib.util
import tarfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _pack():
    spec = importlib.util.spec_from_file_location("pack", ROOT / "tools" / "device" / "pack.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_pack_keeps_whole_files_under_the_limit(tmp_path):
    src, out = tmp_path / "src", tmp_path / "out"
    src.mkdir(), out.mkdir()
    sizes = {"a.pt": 7, "b.pt": 7, "c.pt": 7, "d.pt": 2, "e.pt": 20}  # KiB; e alone exceeds 15
    for name, kib in sizes.items():
        (src / name).write_bytes(bytes([len(name)]) * (kib * 1024))
    (src / "notes.txt").write_text("not a checkpoint")
    assert _pack().main([str(src), str(out), "full", "--max-mib", str(15 / 1024)]) == 0
    tars = sorted(out.glob("full_*.tar"))
    # greedy in name order: a+b (14), c+d (9), e alone (over the limit on its own)
    assert [t.name for t in tars] == ["full_a.tar", "full_b.tar", "full_c.tar"]
    members = {}
    for t in tars:
        with tarfile.open(t) as tar:
            names = tar.getnames()
            members[t.name] = names
            tar.extractall(tmp_path / "back", filter="data")
    assert members == {"full_a.tar": ["a.pt", "b.pt"], "full_b.tar": ["c.pt", "d.pt"], "full_c.tar": ["e.pt"]}
    for name in sizes:
        assert (tmp_path / "back" / name).read_bytes() == (src / name).read_bytes()


def test_pack_of_an_empty_folder_writes_nothing(tmp_path):
    assert _pack().main([str(tmp_path), str(tmp_path), "checkpoints"]) == 0
    assert not list(tmp_path.glob("*.tar"))
