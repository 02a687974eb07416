"""Bad input: every case gets a clear error naming the file, or the good part and the loss."""

from __future__ import annotations

import io
import os
import tarfile
import zipfile

import numpy as np
import pytest

from processing.bus.blf import BlfError, read_blf, write_blf
from processing.ingest.drive import InputError, open_input
from processing.ingest.flights import ingest
from service.cli import main
from tests.busgen import make_log


@pytest.fixture(scope="module")
def log():
    return make_log(30.0)


def write_log(path, log, ids=None, payload=None, t=None, dlc=None):
    write_blf(path, log.logger_time_s if t is None else t, log.ids if ids is None else ids,
              log.payload if payload is None else payload, dlc=dlc)
    return path


def test_truncated_blf_reads_the_good_part_and_reports_the_loss(tmp_path, log):
    full = write_log(tmp_path / "full.BLF", log)
    raw = full.read_bytes()
    cut = tmp_path / "drive"
    cut.mkdir()
    (cut / "04300200.BLF").write_bytes(raw[: int(len(raw) * 0.6)])
    result = ingest(cut)
    fr = result.report["files"][0]
    assert any("file ends inside the object" in p for p in fr["problems"])
    assert "04300200.BLF" in fr["problems"][0]
    n_full = len(read_blf(full))
    assert 0.4 * n_full < fr["frames"] < 0.75 * n_full
    assert len(result.flights) == 1


def test_zero_length_file_is_noted_and_the_rest_read(tmp_path, log):
    write_log(tmp_path / "04300200.BLF", log)
    (tmp_path / "04300300.BLF").write_bytes(b"")
    result = ingest(tmp_path)
    empty = [f for f in result.report["files"] if f["name"] == "04300300.BLF"][0]
    assert "zero-length" in empty["problems"][0]
    assert len(result.flights) == 1


@pytest.mark.parametrize("content", [b"TIME LAT LON\n1 2 3\n" * 50,
                                     bytes(np.random.default_rng(3).integers(0, 256, 5000,
                                                                              dtype=np.uint8))],
                         ids=["text", "random"])
def test_not_a_blf_file_names_the_file(tmp_path, content):
    p = tmp_path / "04300200.BLF"
    p.write_bytes(content)
    with pytest.raises(BlfError, match="04300200.BLF: not a BLF file"):
        read_blf(p)
    with pytest.raises(InputError, match="04300200.BLF: not a BLF file"):
        ingest(tmp_path)


def test_cli_bad_input_exits_non_zero_with_one_line(tmp_path, capsys):
    p = tmp_path / "04300200.BLF"
    p.write_bytes(b"garbage" * 100)
    assert main(["ingest", str(tmp_path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "04300200.BLF" in err
    assert not (tmp_path / "out").exists()


def test_corrupt_container_is_reported_and_the_rest_read(tmp_path, log):
    p = write_log(tmp_path / "04300200.BLF", log)
    raw = bytearray(p.read_bytes())
    second = raw.find(b"LOBJ", 144 + 16)
    raw[second + 60: second + 400] = b"\x00" * 340
    p.write_bytes(bytes(raw))
    b = read_blf(p)
    assert b.notes["corrupt_containers"] >= 1
    assert "does not decompress" in " ".join(b.notes["problems"])
    assert 0 < len(b) < len(log.ids)


def test_frames_that_do_not_fit_the_dbc_are_counted(tmp_path, log):
    ids = log.ids.copy()
    dlc = np.full(ids.size, 8, np.uint8)
    ids[::500] = 0x7AA  # unknown identifier
    dlc[1::700] = 5  # wrong length for its message
    write_log(tmp_path / "04300200.BLF", log, ids=ids, dlc=dlc)
    result = ingest(tmp_path)
    dropped = result.report["files"][0]["dropped"]
    assert dropped["unknown_id"] == int((ids == 0x7AA).sum())
    assert dropped["bad_length"] == int(((dlc == 5) & (ids != 0x7AA)).sum())


def test_duplicates_and_out_of_order_frames_are_handled(tmp_path, log):
    i = np.arange(log.ids.size)
    dup = i[100:110]
    order = np.r_[i, dup]
    t = log.logger_time_s[order].copy()
    t[-10:] += 1e-4  # repeats of the same frames 0.1 ms later
    swap = np.arange(2000, 2010)
    t[swap], t[swap + 1] = t[swap + 1].copy(), t[swap].copy()
    write_log(tmp_path / "04300200.BLF", log, ids=log.ids[order], payload=log.payload[order], t=t)
    result = ingest(tmp_path)
    dropped = result.report["files"][0]["dropped"]
    assert dropped["duplicate"] == 10
    assert dropped["out_of_order_reordered"] >= 1
    assert np.all(np.diff(result.flights[0].streams["imu"]["gps_time_s"]) > 0)


def _zip(path, members):
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for name, data in members:
            z.writestr(name, data)
    return path


@pytest.mark.parametrize("name,match", [("../evil.BLF", "climbs out"),
                                        ("drive/../../evil.BLF", "climbs out"),
                                        ("/etc/evil.BLF", "absolute path"),
                                        ("C:/evil.BLF", "absolute path")])
def test_archive_with_escaping_paths_is_refused(tmp_path, name, match):
    z = _zip(tmp_path / "dump.zip", [(name, b"x")])
    with pytest.raises(InputError, match=match):
        open_input(z)
    assert not (tmp_path / "evil.BLF").exists()


def test_tar_with_symlink_is_refused(tmp_path):
    t = tmp_path / "dump.tar.gz"
    with tarfile.open(t, "w:gz") as tf:
        info = tarfile.TarInfo("drive/04300200.BLF")
        info.type = tarfile.SYMTYPE
        info.linkname = "/etc/passwd"
        tf.addfile(info)
    with pytest.raises(InputError, match="is a link"):
        open_input(t)


def test_zip_with_symlink_is_refused(tmp_path):
    z = tmp_path / "dump.zip"
    with zipfile.ZipFile(z, "w") as zf:
        info = zipfile.ZipInfo("drive/link.BLF")
        info.external_attr = (0o120777 << 16)
        zf.writestr(info, "/etc/passwd")
    with pytest.raises(InputError, match="symbolic link"):
        open_input(z)


def test_symlink_in_a_folder_is_ignored_not_followed(tmp_path, log):
    write_log(tmp_path / "04300200.BLF", log)
    os.symlink("/etc/passwd", tmp_path / "04300300.BLF")
    contents = open_input(tmp_path)
    ignored = {f.relative: f.note for f in contents.ignored}
    assert "symbolic link" in ignored["04300300.BLF"]


def test_decompression_bomb_is_refused_before_unpacking(tmp_path):
    z = _zip(tmp_path / "bomb.zip", [("drive/04300200.TXT", b"\x00" * (64 * 1024**2))])
    assert z.stat().st_size < 1024**2
    with pytest.raises(InputError, match="decompression bomb"):
        open_input(z)


def test_member_count_limit(tmp_path):
    from processing.ingest.drive import ArchiveLimits

    z = _zip(tmp_path / "many.zip", [(f"f{i}.dat", b"1") for i in range(50)])
    with pytest.raises(InputError, match="members, more than the limit"):
        open_input(z, limits=ArchiveLimits(max_members=20))


def test_zip_and_tar_of_a_drive_read_like_the_folder(tmp_path, log):
    drive = tmp_path / "drive"
    drive.mkdir()
    write_log(drive / "04300200.BLF", log)
    (drive / "System Volume Information").mkdir()
    (drive / "System Volume Information" / "IndexerVolumeGuid").write_bytes(b"{x}")
    z = _zip(tmp_path / "d.zip", [(f"drive/{p.relative_to(drive).as_posix()}", p.read_bytes())
                                  for p in drive.rglob("*") if p.is_file()])
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        tf.add(drive, arcname="drive")
    t = tmp_path / "d.tgz"
    t.write_bytes(buf.getvalue())
    rows = []
    for src in (drive, z, t, drive / "04300200.BLF"):
        r = ingest(src)
        rows.append(r.flights[0].report["rows"])
        if src != drive / "04300200.BLF":
            assert any("system folder" in i["reason"] for i in r.report["ignored"])
    assert all(r == rows[0] for r in rows)
