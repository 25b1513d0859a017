"""Uploads that lie or reach out (issue 25, findings 3-6), on a real server: a zip whose entry lies about its size or
CRC, a 5000-character hand name, the bundled hands' names and their mirrored ``_left`` / ``_right`` variants, and
hand and object models (URDF, MJCF, a zip) that reference files outside their own upload (absolute paths,
``file://``, ``..``, ``<compiler meshdir>``, ``<include>``, a link). Each is a 4xx that names what is wrong, stores
nothing (no store folder, no database row, no leftover upload) and shows no server path."""

from __future__ import annotations

import io
import os
import struct
import zipfile

import pytest
from api_harness import running_studio

TINY_HAND = """<mujoco model="tiny"><worldbody><body name="palm">{extra}<geom type="box" size="0.04 0.04 0.01"/>
<body name="ff" pos="0 0 0.06"><joint name="ff_j" type="hinge" axis="1 0 0"/><geom type="capsule"
fromto="0 0 0 0 0 0.04" size="0.008"/></body></body></worldbody>{assets}</mujoco>"""
OBJ = "v 0 0 0\nv 0.05 0 0\nv 0 0.05 0\nv 0 0 0.05\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    with running_studio(tmp_path_factory.mktemp("uploads")) as st:
        st.outside = tmp_path_factory.mktemp("server-files")
        (st.outside / "secret.obj").write_text(OBJ)
        (st.outside / "secret.xml").write_text("<mujoco/>")
        yield st


def _state(studio) -> tuple:
    settings = studio.app.state.settings
    hands = sorted(p.name for p in settings.hand_store.glob("*")) if settings.hand_store.exists() else []
    objects = sorted(p.name for p in settings.object_store.glob("*")) if settings.object_store.exists() else []
    uploads = settings.cache_dir / "uploads"
    left = sorted(p.name for p in uploads.glob("*")) if uploads.exists() else []
    with studio.http("admin") as c:
        names = ([h["name"] for h in c.get("/api/hands").json()["items"]],
                 [o["name"] for o in c.get("/api/objects").json()["items"]])  # fmt: skip
    return hands, objects, left, names


def _no_server_path(studio, message: str) -> None:
    settings = studio.app.state.settings
    for path in (settings.resolved_data_dir, settings.cache_dir / "uploads", studio.outside, "/tmp/"):
        assert str(path) not in message, message
    assert "upload-" not in message, message


def _refused(studio, route: str, name: str, payload: bytes, data: dict, status: int, code: str) -> str:
    with studio.http("admin") as c:
        r = c.post(route, files={"file": (name, payload, "application/octet-stream")}, data=data)
    assert r.status_code == status, r.text
    error = r.json()["error"]
    assert error["code"] == code, error
    _no_server_path(studio, error["message"])
    return error["message"]


def _zip(entries: dict[str, bytes | str]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, data in entries.items():
            zf.writestr(name, data)
    return buf.getvalue()


def _patch_zip(data: bytes, *, size: int | None = None, crc: int | None = None) -> bytes:
    """The archive with its (one) entry's stated uncompressed size and/or CRC-32 rewritten, in both headers."""
    out = bytearray(data)
    local, central = out.index(b"PK\x03\x04"), out.index(b"PK\x01\x02")
    if size is not None:
        struct.pack_into("<I", out, local + 22, size)
        struct.pack_into("<I", out, central + 24, size)
    if crc is not None:
        struct.pack_into("<I", out, local + 14, crc)
        struct.pack_into("<I", out, central + 16, crc)
    return bytes(out)


def test_a_zip_entry_lying_about_its_size_or_crc_is_a_400(studio):
    before = _state(studio)
    model = TINY_HAND.format(extra="", assets="") + "<!--" + "x" * (2 << 20) + "-->"  # 2 MiB, a few KiB zipped
    honest = _zip({"hand/tiny.xml": model})
    for lie in (_patch_zip(honest, size=10), _patch_zip(honest, crc=0xDEADBEEF), _patch_zip(honest, size=10, crc=0)):
        message = _refused(studio, "/api/hands", "hand.zip", lie, {"name": "liar"}, 400, "bad_zip")
        assert "tiny.xml" in message
    assert _state(studio) == before


def test_overlong_and_bad_hand_names_are_a_400_with_the_rule(studio):
    before = _state(studio)
    model = TINY_HAND.format(extra="", assets="").encode()
    message = _refused(studio, "/api/hands", "tiny.xml", model, {"name": "h" * 5000}, 400, "bad_name")
    assert "1-64" in message and len(message) < 300
    for bad in ("Bad Name", "a/b", "../x", "x\x00y"):
        _refused(studio, "/api/hands", "tiny.xml", model, {"name": bad}, 400, "bad_name")
    assert _state(studio) == before


@pytest.mark.parametrize("name", ["inspire_left", "shadow_left", "hnu_left", "inspire_right"])
def test_bundled_hands_mirrored_names_are_reserved(studio, name):
    before = _state(studio)
    model = TINY_HAND.format(extra="", assets="").encode()
    message = _refused(studio, "/api/hands", "tiny.xml", model, {"name": name}, 409, "reserved_name")
    assert name in message and "bundled" in message
    assert _state(studio) == before
    with studio.http("annotator") as c:  # the mirrored variant is still the bundled hand's
        view = c.get(f"/api/hands/{name}").json()
        side = name.rsplit("_", 1)[1]
        if side == "left":
            assert view["handedness"] == "left" and view["mirrored_from"] == name.rsplit("_", 1)[0]


def test_a_bundled_hands_own_name_is_refused(studio):
    model = TINY_HAND.format(extra="", assets="").encode()
    _refused(studio, "/api/hands", "tiny.xml", model, {"name": "inspire"}, 409, "conflict")


def _hand_refs(studio) -> list[tuple[str, bytes, str]]:
    """(upload name, payload, the reference the refusal must name): hands."""
    secret = studio.outside / "secret.obj"
    rel = os.path.relpath(secret, studio.app.state.settings.cache_dir / "uploads" / "upload-x")
    mesh = '<geom type="mesh" mesh="m"/>'

    def mjcf(ref: str, compiler: str = "") -> bytes:
        return (compiler + TINY_HAND.format(extra=mesh, assets=f'<asset><mesh name="m" file="{ref}"/></asset>')
                ).replace("<mujoco model=\"tiny\">" + compiler, "<mujoco model=\"tiny\">" + compiler).encode()

    urdf = ('<robot name="r"><link name="palm"><visual><geometry><mesh filename="{ref}"/></geometry></visual></link>'
            '<link name="f"/><joint name="j" type="revolute"><parent link="palm"/><child link="f"/>'
            '<limit lower="0" upper="1" effort="1" velocity="1"/></joint></robot>')
    meshdir = TINY_HAND.format(extra=mesh, assets='<asset><mesh name="m" file="secret.obj"/></asset>').replace(
        '<mujoco model="tiny">', f'<mujoco model="tiny"><compiler meshdir="{studio.outside}"/>')
    return [
        ("tiny.xml", mjcf(str(secret)), str(secret)),
        ("tiny.xml", mjcf("file://" + str(secret)), "file://"),
        ("tiny.xml", mjcf(rel), rel),
        ("tiny.xml", meshdir.encode(), str(studio.outside)),
        ("hand.zip", _zip({"hand/tiny.urdf": urdf.format(ref="../../" + rel)}), "../../"),
        ("hand.zip", _zip({"hand/tiny.urdf": urdf.format(ref=str(secret))}), str(secret)),
        ("hand.zip", _zip({"hand/tiny.urdf": urdf.format(ref="file://" + str(secret))}), "file://"),
    ]


def test_hand_models_referencing_files_outside_their_upload_are_refused(studio):
    before = _state(studio)
    for upload, payload, ref in _hand_refs(studio):
        with studio.http("admin") as c:
            r = c.post("/api/hands", files={"file": (upload, payload, "application/octet-stream")},
                       data={"name": "reacher"})  # fmt: skip
        assert r.status_code == 400, (upload, ref, r.text)
        error = r.json()["error"]
        assert error["code"] == "outside_upload", (ref, error)
        assert ref[:40] in error["message"], (ref, error)  # the reference is named (as given: the client's text)
        assert "outside the upload" in error["message"]
    assert _state(studio) == before


def test_hand_include_outside_the_archive_is_refused(studio):
    model = TINY_HAND.format(extra="", assets=f'<include file="{studio.outside / "secret.xml"}"/>')
    before = _state(studio)
    with studio.http("admin") as c:
        r = c.post("/api/hands", files={"file": ("hand.zip", _zip({"h/tiny.xml": model}), "application/zip")})
    assert r.status_code == 400 and r.json()["error"]["code"] in ("zip_slip", "outside_upload"), r.text
    assert "secret.xml" in r.json()["error"]["message"]
    assert _state(studio) == before


def _object_refs(studio) -> list[tuple[str, bytes, str]]:
    secret = studio.outside / "secret.obj"
    rel = "../../../../../../../../../../" + str(secret).lstrip("/")
    urdf = ('<robot name="o"><link name="body"><visual><geometry><mesh filename="{ref}"/></geometry></visual>'
            '<collision><geometry><box size="0.05 0.05 0.05"/></geometry></collision></link></robot>')
    mjcf = ('<mujoco>{compiler}<asset><mesh name="m" file="{ref}"/></asset><worldbody><body name="o">'
            '<geom type="mesh" mesh="m"/></body></worldbody></mujoco>')
    return [
        ("obj.urdf", urdf.format(ref=str(secret)).encode(), str(secret)),
        ("obj.urdf", urdf.format(ref="file://" + str(secret)).encode(), "file://"),
        ("obj.urdf", urdf.format(ref=rel).encode(), "../../"),
        ("obj.urdf", urdf.format(ref="package://pkg/" + rel).encode(), "package://pkg/"),
        ("obj.xml", mjcf.format(compiler="", ref=str(secret)).encode(), str(secret)),
        ("obj.xml", mjcf.format(compiler="", ref=rel).encode(), "../../"),
        ("obj.xml", mjcf.format(compiler=f'<compiler meshdir="{studio.outside}"/>', ref="secret.obj").encode(),
         str(studio.outside)),
        ("obj.xml", mjcf.format(compiler='<compiler meshdir="../../../../../../../../.."/>',
                                ref=str(secret).lstrip("/")).encode(), "meshdir"),
        ("obj.xml", f'<mujoco><include file="{studio.outside / "secret.xml"}"/></mujoco>'.encode(), "secret.xml"),
    ]


def test_object_models_referencing_files_outside_their_upload_are_refused(studio):
    before = _state(studio)
    for upload, payload, ref in _object_refs(studio):
        with studio.http("admin") as c:
            r = c.post("/api/objects", files={"file": (upload, payload, "application/octet-stream")},
                       data={"category": "other", "name": "thief"})  # fmt: skip
        assert r.status_code == 400, (upload, ref, r.text)
        error = r.json()["error"]
        assert error["code"] == "outside_upload", (ref, error)
        assert ref[:40] in error["message"], (ref, error)
        with studio.http("annotator") as c:
            assert c.get("/api/objects/thief/mesh").status_code == 404
    assert _state(studio) == before


def test_a_link_out_of_the_upload_folder_is_refused(tmp_path):
    from server.core.references import OutsideUploadError, confined_reference

    root = tmp_path / "upload"
    (root / "meshes").mkdir(parents=True)
    (tmp_path / "secret.obj").write_text(OBJ)
    (root / "meshes" / "link.obj").symlink_to(tmp_path / "secret.obj")
    (root / "meshes" / "real.obj").write_text(OBJ)
    assert confined_reference("meshes/real.obj", root, root) == (root / "meshes" / "real.obj").resolve()
    assert confined_reference("package://robot/meshes/real.obj", root, root).name == "real.obj"
    for ref in ("meshes/link.obj", "../secret.obj", str(tmp_path / "secret.obj"), "file:///etc/passwd",
                "http://example.com/x.obj", "meshes/../../secret.obj", "C:/x.obj", "a\x00b"):  # fmt: skip
        with pytest.raises(OutsideUploadError) as info:
            confined_reference(ref, root, root)
        assert info.value.code == "outside_upload"


def test_a_symbolic_link_inside_a_hand_zip_is_refused(studio):
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("h/tiny.xml", TINY_HAND.format(extra="", assets=""))
        link = zipfile.ZipInfo("h/meshes/m.obj")
        link.external_attr = (0o120777 << 16)
        zf.writestr(link, str(studio.outside / "secret.obj"))
    before = _state(studio)
    _refused(studio, "/api/hands", "hand.zip", buf.getvalue(), {"name": "linker"}, 400, "zip_slip")
    assert _state(studio) == before


def test_error_replies_show_no_server_path(studio):
    """Importers name the files they read (the upload's temporary copy): the reply names the client's file only."""
    for route, name, payload, data in [
        ("/api/hands", "broken.xml", b"<mujoco><worldbody>", {"name": "broken"}),
        ("/api/hands", "hand.zip", _zip({"h/readme.txt": "no model"}), {"name": "broken"}),
        ("/api/objects", "broken.urdf", b"<robot", {"category": "other"}),
        ("/api/objects", "broken.xml", b"<mujoco><worldbody><body/></worldbody></mujoco>", {"category": "other"}),
        ("/api/objects", "flat.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", {"category": "other"}),
    ]:
        with studio.http("admin") as c:
            r = c.post(route, files={"file": (name, payload, "application/octet-stream")}, data=data)
        assert 400 <= r.status_code < 500, r.text
        _no_server_path(studio, r.json()["error"]["message"])
