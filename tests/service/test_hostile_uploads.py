"""Hostile uploads, generated: at least ``N_VARIANTS`` bodies (path traversal, links and
devices, bombs, truncations, bit flips, random bytes, huge and malformed multipart headers,
too many members, nested archives), each posted to the API in process.

Every answer must be below 500 and in the error schema when it is a 4xx, no answer may
contain an absolute server path, and a refused upload leaves no byte behind (nothing in
``work/uploads`` or ``work/tmp``, no stored dump, no catalog row, no job sent).
"""

from __future__ import annotations

import io
import random
import re
import tarfile
import zipfile

import pytest
from sqlalchemy import func, select

from service.catalog.db import session_scope
from service.catalog.models import Dump
from tests.service.conftest import busgen_dump
from tests.service.inproc import make_inproc

N_VARIANTS = 1100
SEED = 20261216
LIMIT = 2 * 1024**2
ABSOLUTE = re.compile(r"(?<![\w.:/])/(tmp|var|home|root|srv|opt|usr|etc|work|data)/")
NAMES = ["../", "../../", "/", "/etc/", "C:\\", "..\\", "./", "a/../../", "\x00", "dir/",
         "é/", "x" * 300 + "/", "~/", "//", "\\\\server\\share\\"]
SUFFIXES = [".zip", ".tgz", ".tar", ".tar.gz", ".tar.bz2", ".tar.xz", ".BLF", ".blf", ".asc",
            ".TXT", "", ".bin", ".zip.BLF"]


def zip_of(members: list[tuple[str, bytes, int]]) -> bytes:
    """A zip of (name, data, unix mode) members; mode 0o120777 makes a symbolic link."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data, mode in members:
            info = zipfile.ZipInfo(name)
            info.external_attr = mode << 16
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, data)
    return buf.getvalue()


def tar_of(members: list[tuple[str, bytes, bytes]], mode: str = "w:gz") -> bytes:
    """A tar of (name, data, type) members, type one of tarfile's (links, devices, fifos)."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode=mode) as tf:
        for name, data, kind in members:
            info = tarfile.TarInfo(name)
            info.type = kind
            if kind in (tarfile.SYMTYPE, tarfile.LNKTYPE):
                info.linkname = "/etc/passwd"
            if kind == tarfile.REGTYPE:
                info.size = len(data)
                tf.addfile(info, io.BytesIO(data))
            else:
                tf.addfile(info)
    return buf.getvalue()


def multipart(parts: list[tuple[dict[str, str], bytes]], boundary: str = "hostileb"
              ) -> tuple[bytes, str]:
    out = bytearray()
    for headers, data in parts:
        out += f"--{boundary}\r\n".encode()
        for k, v in headers.items():
            out += f"{k}: {v}\r\n".encode("utf-8", "surrogateescape")
        out += b"\r\n" + data + b"\r\n"
    out += f"--{boundary}--\r\n".encode()
    return bytes(out), f"multipart/form-data; boundary={boundary}"


def file_part(name: str, data: bytes, field: str = "file") -> tuple[dict, bytes]:
    return {"Content-Disposition": f'form-data; name="{field}"; filename="{name}"'}, data


class Variants:
    """Deterministic generator of hostile upload bodies, by family."""

    def __init__(self, blf: bytes, seed: int):
        self.rng = random.Random(seed)
        self.blf = blf
        self.good_zip = zip_of([("04300200.BLF", blf, 0o100644)])
        self.good_tar = tar_of([("04300200.BLF", blf, tarfile.REGTYPE)])
        self.bombs = [zip_of([("04300200.BLF", b"\0" * n, 0o100644)])
                      for n in (3 * 1024**2, 12 * 1024**2)]

    def name(self) -> str:
        r = self.rng
        return "".join(r.choice(NAMES) for _ in range(r.randint(1, 3))) + \
            r.choice(["04300200.BLF", "passwd", "x.TXT", ".bashrc", ""])

    def traversal_zip(self):
        members = [(self.name(), self.blf[: self.rng.randint(0, 4096)], 0o100644)]
        if self.rng.random() < 0.5:
            members.append(("04300200.BLF", self.blf, 0o100644))
        return "drive.zip", zip_of(members)

    def link_zip(self):
        mode = self.rng.choice([0o120777, 0o020644, 0o060644, 0o010644])  # link, devices, fifo
        return "drive.zip", zip_of([("04300200.BLF", self.blf, 0o100644),
                                    (self.name() or "l", b"/etc/passwd", mode)])

    def traversal_tar(self):
        kind = self.rng.choice([tarfile.REGTYPE, tarfile.SYMTYPE, tarfile.LNKTYPE,
                                tarfile.CHRTYPE, tarfile.BLKTYPE, tarfile.FIFOTYPE])
        mode = self.rng.choice(["w:gz", "w", "w:bz2", "w:xz"])
        members = [("04300200.BLF", self.blf, tarfile.REGTYPE), (self.name() or "x", b"1", kind)]
        return self.rng.choice(["drive.tgz", "drive.tar", "drive.tar.bz2"]), \
            tar_of(members, mode)

    def bomb(self):
        return "drive.zip", self.rng.choice(self.bombs)

    def truncated(self):
        data = self.rng.choice([self.good_zip, self.good_tar])
        return self.rng.choice(["drive.zip", "drive.tgz"]), \
            data[: self.rng.randint(0, len(data) - 1)]

    def bit_flips(self):
        data = bytearray(self.rng.choice([self.good_zip, self.good_tar]))
        for _ in range(self.rng.randint(1, 20)):
            data[self.rng.randrange(len(data))] ^= 1 << self.rng.randrange(8)
        return self.rng.choice(["drive.zip", "drive.tgz"]), bytes(data)

    def random_bytes(self):
        n = self.rng.choice([0, 1, 7, 512, 4096, 65536])
        return "drive" + self.rng.choice(SUFFIXES), self.rng.randbytes(n)

    def many_members(self):
        n = self.rng.randint(60, 200)  # the test's archive_max_members is 50
        return "drive.zip", zip_of([(f"f{i}.TXT", b"x", 0o100644) for i in range(n)])

    def nested(self):
        inner = self.rng.choice([self.good_zip, self.bombs[0], self.good_tar])
        return "drive.zip", zip_of([("inner.zip", inner, 0o100644)])

    FAMILIES = ("traversal_zip", "link_zip", "traversal_tar", "bomb", "truncated",
                "bit_flips", "random_bytes", "many_members", "nested")

    def body(self, i: int) -> tuple[str, bytes, str]:
        """Variant ``i``: (family, body, content type); every 10th has hostile framing."""
        family = self.FAMILIES[i % len(self.FAMILIES)]
        name, data = getattr(self, family)()
        parts = [file_part(name, data)]
        if i % 10 == 9:
            return ("framing", *self.framing(parts))
        return (family, *multipart(parts))

    def framing(self, parts) -> tuple[bytes, str]:
        r = self.rng.randrange(7)
        if r == 0:  # a huge file name
            return multipart([file_part("A" * 20000 + ".BLF" + "B" * 50000, self.blf)])
        if r == 1:  # many small fields
            return multipart(parts + [({"Content-Disposition": f'form-data; name="f{k}"'},
                                       b"v") for k in range(500)])
        if r == 2:  # a small field over its limit
            return multipart(parts + [({"Content-Disposition": 'form-data; name="aircraft"'},
                                       b"#" * (1024**2 + 10))])
        if r == 3:  # a huge part header
            return multipart([({"Content-Disposition": 'form-data; name="file"; '
                                "filename=\"a.BLF\"", "X-Pad": "p" * 200_000}, self.blf)])
        if r == 4:  # a body that is not multipart at all
            return self.rng.randbytes(2048), "multipart/form-data; boundary=hostileb"
        if r == 5:  # the boundary never closed
            body, ctype = multipart(parts)
            return body[: -len("--hostileb--\r\n")], ctype
        return multipart(parts, boundary="b" * 70)[0], "multipart/form-data; boundary=" \
            + "c" * 70  # a boundary that does not match


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    return make_inproc(tmp_path_factory.mktemp("hostile"), max_upload_bytes=LIMIT,
                       archive_max_members=50)


def left_behind(api) -> list[str]:
    work = api.settings.work_dir
    return [str(p.relative_to(work)) for d in ("uploads", "tmp") if (work / d).exists()
            for p in (work / d).rglob("*")]


def test_hostile_uploads(api, tmp_path):
    blf = busgen_dump(tmp_path / "04300200.BLF", seconds=20).read_bytes()
    gen = Variants(blf, SEED)
    h = api.headers("uploader")
    counts = {"sent": 0, "5xx": 0, "refused": 0, "accepted": 0, "absolute_paths": 0,
              "left_behind": 0}
    families: dict[str, int] = {}
    accepted = set()
    for i in range(N_VARIANTS):
        family, body, ctype = gen.body(i)
        families[family] = families.get(family, 0) + 1
        r = api.client.post("/api/v1/uploads", content=body,
                            headers={**h, "Content-Type": ctype})
        counts["sent"] += 1
        assert r.status_code < 500, (i, family, r.text[:500])
        counts["absolute_paths"] += bool(ABSOLUTE.search(r.text))
        assert not ABSOLUTE.search(r.text), (i, family, r.text[:500])
        if r.status_code == 202:
            counts["accepted"] += 1
            accepted.add(r.json()["dump_id"])
        else:
            counts["refused"] += 1
            err = r.json()["error"]
            assert err["status"] == r.status_code and err["code"] and err["message"]
        left = left_behind(api)
        counts["left_behind"] += len(left)
        assert not left, (i, family, left)
    with session_scope(api.settings.catalog) as s:
        stored = s.scalar(select(func.count()).select_from(Dump))
    dumps = api.settings.data_dir / "store" / "dumps"
    on_disk = len(list(dumps.iterdir())) if dumps.exists() else 0
    assert stored == on_disk == len(accepted) == len(api.sent)
    print(f"hostile uploads: {counts} by family {families}")
    assert counts["sent"] >= 1000 and counts["5xx"] == 0 and counts["refused"] > 900
