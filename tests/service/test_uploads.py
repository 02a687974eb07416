"""Corrupt, truncated, hostile and oversized uploads: a 4xx with the reason, nothing stored."""

from __future__ import annotations

import io
import json
import socket
import tarfile
import zipfile

import httpx
import pytest
from sqlalchemy import func, select

from service.catalog.db import session_scope
from service.catalog.models import Dump, Job
from tests.service.conftest import busgen_dump, make_stack
from tests.service.inproc import make_inproc

LIMIT = 2 * 1024**2


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    return make_inproc(tmp_path_factory.mktemp("uploads"), max_upload_bytes=LIMIT)


@pytest.fixture(scope="module")
def blf(tmp_path_factory):
    return busgen_dump(tmp_path_factory.mktemp("blf") / "04300200.BLF", seconds=20).read_bytes()


def nothing_stored(api) -> None:
    with session_scope(api.settings.catalog) as s:
        assert s.scalar(select(func.count()).select_from(Dump)) == 0
        assert s.scalar(select(func.count()).select_from(Job)) == 0
    store = api.settings.data_dir / "store" / "dumps"
    assert not store.exists() or not any(store.iterdir())
    uploads = api.settings.work_dir / "uploads"
    assert not uploads.exists() or not any(uploads.iterdir())
    assert not api.sent


def zip_bytes(members: dict[str, bytes], links: dict[str, str] | None = None) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
        for name, target in (links or {}).items():
            info = zipfile.ZipInfo(name)
            info.external_attr = (0o120777 << 16)
            zf.writestr(info, target)
    return buf.getvalue()


def tar_bytes(members: dict[str, bytes], symlinks: dict[str, str] | None = None) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tf.addfile(info, io.BytesIO(data))
        for name, target in (symlinks or {}).items():
            info = tarfile.TarInfo(name)
            info.type, info.linkname = tarfile.SYMTYPE, target
            tf.addfile(info)
    return buf.getvalue()


def hostile_cases(blf: bytes) -> dict[str, tuple[str, bytes, str]]:
    good_zip = zip_bytes({"04300200.BLF": blf})
    return {
        "zip_dotdot": ("drive.zip", zip_bytes({"../../etc/04300200.BLF": blf}), "'..'"),
        "zip_absolute": ("drive.zip", zip_bytes({"/etc/04300200.BLF": blf}), "absolute"),
        "zip_symlink": ("drive.zip", zip_bytes({"04300200.BLF": blf},
                                               {"evil": "/etc/passwd"}), "symbolic link"),
        "tar_symlink": ("drive.tgz", tar_bytes({"04300200.BLF": blf}, {"x.BLF": "/etc/passwd"}),
                        "link"),
        "tar_dotdot": ("drive.tgz", tar_bytes({"../04300200.BLF": blf}), "'..'"),
        "zip_bomb": ("drive.zip", zip_bytes({"04300200.BLF": b"\0" * (40 * 1024**2)}),
                     "bomb"),
        "zip_truncated": ("drive.zip", good_zip[: len(good_zip) // 2], "not a readable"),
        "no_raw_log": ("drive.zip", zip_bytes({"notes.doc": b"hello"}), "no raw CAN log"),
        "empty": ("04300200.zip", b"", "no raw CAN log"),
    }


@pytest.mark.parametrize("case", ["zip_dotdot", "zip_absolute", "zip_symlink", "tar_symlink",
                                  "tar_dotdot", "zip_bomb", "zip_truncated", "no_raw_log",
                                  "empty"])
def test_hostile_or_corrupt_archive_is_422_and_nothing_is_stored(api, blf, case):
    name, data, reason = hostile_cases(blf)[case]
    r = api.client.post("/api/v1/uploads", files={"file": (name, data)},
                        headers=api.headers("uploader"))
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["code"] == "bad_input" and reason in err["message"], err
    nothing_stored(api)


def test_client_filename_cannot_escape(api, blf):
    r = api.client.post("/api/v1/uploads", files={"file": ("../../../04300200.BLF", blf)},
                        headers=api.headers("uploader"))
    assert r.status_code == 202, r.text
    dump = r.json()["dump_id"]
    stored = list((api.settings.data_dir / "store" / "dumps" / dump).iterdir())
    assert [p.name for p in stored] == ["04300200.BLF"]
    assert len(api.sent) == 1


def test_bad_aircraft_file_is_422(tmp_path, blf):
    api = make_inproc(tmp_path)
    r = api.client.post("/api/v1/uploads", headers=api.headers("uploader"),
                        files={"file": ("04300200.BLF", blf),
                               "aircraft": ("aircraft.toml", b"[positions]\ngps1 = 3\n")})
    assert r.status_code == 422 and "gps1" in r.json()["error"]["message"]


def test_missing_file_field_and_wrong_media_type(api):
    h = api.headers("uploader")
    r = api.client.post("/api/v1/uploads", files={"other": ("x", b"1")}, headers=h)
    assert r.status_code == 422 and "'file'" in r.json()["error"]["message"]
    r = api.client.post("/api/v1/uploads", content=b"raw", headers={**h,
                        "Content-Type": "application/octet-stream"})
    assert r.status_code == 415
    nothing_stored_but_earlier = api.settings.work_dir / "uploads"
    assert not any(nothing_stored_but_earlier.iterdir())


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    s = make_stack(tmp_path_factory.mktemp("live-uploads"), max_upload_bytes=LIMIT)
    try:
        s.start("api")
        yield s
    finally:
        s.stop()


def test_oversized_content_length_is_413_before_the_body(live):
    with socket.create_connection((live.settings.host, live.settings.port), timeout=10) as s:
        s.sendall(b"POST /api/v1/uploads HTTP/1.1\r\nHost: x\r\n"
                  b"Authorization: Bearer " + live.tokens["uploader"].encode() + b"\r\n"
                  b"Content-Type: multipart/form-data; boundary=b\r\n"
                  b"Content-Length: 100000000000\r\n\r\n")
        reply = ""
        while "}}" not in reply:
            chunk = s.recv(65536).decode()
            if not chunk:
                break
            reply += chunk
    assert reply.startswith("HTTP/1.1 413"), reply
    assert '"too_large"' in reply


def test_oversized_streamed_body_is_413_and_nothing_is_kept(live):
    def body():
        yield b"--b\r\nContent-Disposition: form-data; name=\"file\"; filename=\"a.BLF\"\r\n\r\n"
        for _ in range(8):
            yield b"\0" * (512 * 1024)
        yield b"\r\n--b--\r\n"

    r = httpx.post(f"{live.url}/api/v1/uploads", content=body(), timeout=30,
                   headers={"Authorization": f"Bearer {live.tokens['uploader']}",
                            "Content-Type": "multipart/form-data; boundary=b"})
    assert r.status_code == 413 and "while it was received" in r.json()["error"]["message"]
    uploads = live.settings.work_dir / "uploads"
    assert not uploads.exists() or not any(uploads.iterdir())
    with session_scope(live.settings.catalog) as s:
        assert s.scalar(select(func.count()).select_from(Dump)) == 0


def raw_request(live, head: bytes) -> str:
    with socket.create_connection((live.settings.host, live.settings.port), timeout=10) as s:
        try:
            s.sendall(head)
        except (BrokenPipeError, ConnectionResetError):
            pass  # the server answered and closed before reading it all
        reply = b""
        while chunk := s.recv(65536):
            reply += chunk
    return reply.decode("utf-8", "replace")


@pytest.mark.parametrize("header", [b"Content-Length: abc", b"Content-Length: -1",
                                    b"Content-Length: 1, 2", b"Transfer-Encoding: bogus",
                                    b"Bad Header Without Colon", b"X-\x01: control",
                                    b"X-Huge: " + b"h" * 40_000])
def test_malformed_headers_are_400_in_the_error_schema(live, header):
    reply = raw_request(live, b"POST /api/v1/uploads HTTP/1.1\r\nHost: x\r\n" + header +
                        b"\r\n\r\n")
    status, _, rest = reply.partition("\r\n")
    assert status.startswith("HTTP/1.1 4"), reply
    body = rest.split("\r\n\r\n", 1)[1]
    err = json.loads(body)["error"]
    assert err["status"] == int(status.split()[1]) and err["code"] and err["message"]
