"""The bundle store through HTTP (upload, activate, roll back, delete, retention, restart)
and the archive extraction's refusals, on a real uvicorn and real bundle files."""

import io
import json
import tarfile
from pathlib import Path

import numpy as np
import pytest

from handpose.bundle import MANIFEST
from service.archives import ArchiveError, extract_archive
from service.registry import RegistryError
from tests.support.bundles import upload, variant
from tests.support.jobs import shipped_bundle
from tests.support.server import assert_error, start_server, stb_request

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = ROOT / "models" / "bundles"


def bundle_bytes() -> int:
    return sum(p.stat().st_size for p in shipped_bundle().rglob("*") if p.is_file())


def tar_gz(entries: list[tuple[tarfile.TarInfo, bytes | None]]) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        for info, data in entries:
            if data is not None:
                info.size = len(data)
            tar.addfile(info, io.BytesIO(data) if data is not None else None)
    return buf.getvalue()


def file_entry(name: str, data: bytes) -> tuple[tarfile.TarInfo, bytes]:
    return tarfile.TarInfo(name), data


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    size = bundle_bytes()
    server = start_server(tmp_path_factory.mktemp("registry") / "data", keep_bundles=3, max_batch=4,
                          max_unpacked_bytes=size + (1 << 20), max_bundle_bytes=size + (8 << 20))
    yield server, tmp_path_factory.mktemp("variants")
    server.stop()


def pose(c):
    files, data = stb_request()
    r = c.post("/v1/pose", files=files, data=data)
    assert r.status_code == 200, r.text
    return r.json()


def test_fresh_store_serves_the_shipped_bundle(store):
    server, _ = store
    with server.client() as c:
        listing = c.get("/v1/bundles").json()
    assert listing["active"] == shipped_bundle().name and listing["previous"] is None
    assert [b["bundle_id"] for b in listing["bundles"]] == [shipped_bundle().name]
    assert json.loads((server.data_dir / "active.json").read_text())["active"] == shipped_bundle().name


def test_rollback_without_previous(store):
    server, _ = store
    with server.client() as c:
        assert_error(c.post("/v1/bundles/rollback", headers=server.admin()), 409, "no_previous_bundle")


def test_archive_round_trip(store, tmp_path):
    server, _ = store
    with server.client() as c:
        r = c.get(f"/v1/bundles/{shipped_bundle().name}/archive")
    assert r.status_code == 200 and r.headers["content-type"] == "application/gzip"
    out = tmp_path / "x"
    out.mkdir()
    (tmp_path / "a.tar.gz").write_bytes(r.content)
    extract_archive(tmp_path / "a.tar.gz", out, 1 << 30, 64, strip_top=True)
    for name in json.loads((shipped_bundle() / MANIFEST).read_text())["files"]:
        assert (out / name).read_bytes() == (shipped_bundle() / name).read_bytes()


def test_upload_activate_rollback_delete(store):
    server, tmp = store
    a = shipped_bundle().name
    with server.client() as c:
        before = pose(c)
        r = upload(c, variant(tmp, "variant-b"))
        assert r.status_code == 201, r.text
        assert r.json()["bundle_id"] == "variant-b" and not r.json()["active"]
        assert_error(upload(c, variant(tmp, "variant-b")), 409, "bundle_exists")
        assert pose(c)["bundle_id"] == a  # stored, not yet serving

        r = c.post("/v1/bundles/variant-b/activate", headers=server.admin())
        assert r.json() == {"active": "variant-b", "previous": a}
        after = pose(c)
        assert after["bundle_id"] == "variant-b"
        # Twice the reference bone: twice the millimetres (the named bundle computed it).
        assert np.allclose(after["view1"]["joints_mm"], 2.0 * np.asarray(before["view1"]["joints_mm"]), atol=1e-3)
        assert_error(c.delete("/v1/bundles/variant-b", headers=server.admin()), 409, "bundle_active")
        assert 'bundle_id="variant-b"} 1.0' in c.get("/metrics").text

        assert c.post("/v1/bundles/rollback", headers=server.admin()).json() == {"active": a, "previous": "variant-b"}
        assert pose(c)["bundle_id"] == a
        assert c.delete("/v1/bundles/variant-b", headers=server.admin()).status_code == 204
        listing = c.get("/v1/bundles").json()
        assert listing["previous"] is None and [b["bundle_id"] for b in listing["bundles"]] == [a]
        assert_error(c.get("/v1/bundles/variant-b"), 404, "bundle_not_found")


def test_corrupt_upload_is_refused_and_the_old_bundle_serves(store):
    server, tmp = store
    with server.client() as c:
        active = c.get("/readyz").json()["bundle_id"]
        assert_error(upload(c, variant(tmp, "tampered", tamper=True), activate="true"), 422, "bundle_invalid")
        assert_error(upload(c, b"\x1f\x8b this is no archive"), 400, "archive_invalid")
        assert_error(upload(c, tar_gz([file_entry("b/readme.txt", b"hi")])), 422, "bundle_invalid")
        assert pose(c)["bundle_id"] == active
        assert [b["bundle_id"] for b in c.get("/v1/bundles").json()["bundles"]] == [active]
    assert not any((server.data_dir / "tmp").iterdir())  # nothing half-stored


@pytest.mark.parametrize("kind", ["dotdot", "absolute", "symlink", "hardlink", "device"])
def test_unsafe_archive_is_refused(store, kind):
    server, _ = store
    if kind == "dotdot":
        entries = [file_entry("b/../../escape.txt", b"x")]
    elif kind == "absolute":
        entries = [file_entry("/tmp/escape.txt", b"x")]
    else:
        info = tarfile.TarInfo("b/link")
        info.type = {"symlink": tarfile.SYMTYPE, "hardlink": tarfile.LNKTYPE, "device": tarfile.CHRTYPE}[kind]
        info.linkname = "/etc/passwd"
        entries = [(info, None)]
    with server.client() as c:
        assert_error(upload(c, tar_gz(entries)), 400, "archive_unsafe")
    assert not (server.data_dir.parent / "escape.txt").exists()


def test_unpacked_size_limit(store):
    server, _ = store
    size = bundle_bytes() + (1 << 20) + 1
    with server.client() as c:
        assert_error(upload(c, tar_gz([file_entry("b/zeros.bin", b"\0" * size)])), 413, "archive_too_large")


def test_upload_limits_and_type(store):
    server, _ = store
    with server.client() as c:
        big = b"\0" * (bundle_bytes() + (8 << 20) + 1)
        assert_error(upload(c, big), 413, "payload_too_large")
        r = c.post("/v1/bundles", content=b"x", headers={**server.admin(), "Content-Type": "text/plain"})
        assert_error(r, 415, "unsupported_media_type")
        assert_error(upload(c, b"", ), 400, "archive_invalid")


def test_retention_keeps_the_last_n(store):
    server, tmp = store
    with server.client() as c:
        for name in ("keep-1", "keep-2", "keep-3"):
            assert upload(c, variant(tmp, name, 1.0)).status_code == 201
        ids = [b["bundle_id"] for b in c.get("/v1/bundles").json()["bundles"]]
    # keep 3: the active (shipped) one always stays, the oldest other arrival goes.
    assert ids == [shipped_bundle().name, "keep-2", "keep-3"]


@pytest.mark.slow
def test_restart_serves_what_the_pointer_says(store):
    server, variants = store  # its own bundle: the test runs alone too (-m slow)
    with server.client() as c:
        before = c.get("/v1/bundles").json()["active"]
        assert upload(c, variant(variants, "restart-1", 1.0)).status_code == 201
        assert c.post("/v1/bundles/restart-1/activate", headers=server.admin()).status_code == 200
    assert server.stop() in (0, -15)  # uvicorn re-raises the SIGTERM it handled
    again = start_server(server.data_dir, max_batch=4)
    try:
        with again.client() as c:
            assert c.get("/readyz").json()["bundle_id"] == "restart-1"
            assert c.get("/v1/bundles").json()["previous"] == before
    finally:
        again.stop()


def test_store_without_bundles_is_unready_until_one_is_uploaded(tmp_path):
    empty = tmp_path / "no-shipped-bundles"
    empty.mkdir()
    server = start_server(tmp_path / "data", ready=False, shipped_bundles_dir=empty, max_batch=4)
    try:
        with server.client() as c:
            assert c.get("/healthz").status_code == 200
            assert_error(c.get("/readyz"), 503, "no_active_bundle")
            files, data = stb_request()
            assert_error(c.post("/v1/pose", files=files, data=data), 503, "no_active_bundle")
            assert upload(c, variant(tmp_path, "first", 1.0), activate="true").status_code == 201
            assert c.get("/readyz").json()["bundle_id"] == "first"
            assert pose(c)["bundle_id"] == "first"
    finally:
        server.stop()


def test_extract_archive_refusals(tmp_path):
    cases = {"dotdot": [file_entry("../x", b"1")], "absolute": [file_entry("/x", b"1")],
             "many": [file_entry(f"f{i}", b"1") for i in range(5)], "big": [file_entry("f", b"1" * 100)]}
    for name, entries in cases.items():
        archive = tmp_path / f"{name}.tar.gz"
        archive.write_bytes(tar_gz(entries))
        dest = tmp_path / name
        dest.mkdir()
        with pytest.raises(ArchiveError) as err:
            extract_archive(archive, dest, max_bytes=50, max_members=4, strip_top=True)
        assert err.value.code in {"archive_unsafe", "archive_invalid", "archive_too_large"}
        # Every entry is checked before one is written (a size is known only while writing).
        assert err.value.code == "archive_too_large" or not any(dest.iterdir()), name
    assert not (tmp_path.parent / "x").exists()


def test_the_same_rules_for_a_zip_of_pairs(tmp_path):
    """A job's pairs (.zip or any .tar) are unpacked by the same function under the same rules."""
    import io
    import zipfile

    def zipped(entries: dict[str, bytes]) -> Path:
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as z:
            for name, data in entries.items():
                z.writestr(name, data)
        path = tmp_path / f"{len(list(tmp_path.iterdir()))}.zip"
        path.write_bytes(buf.getvalue())
        return path

    def refused(archive: Path, **limits) -> str:
        dest = tmp_path / f"out-{archive.stem}"
        dest.mkdir()
        with pytest.raises(ArchiveError) as err:
            extract_archive(archive, dest, limits.get("max_bytes", 1000), limits.get("max_members", 4), zip_ok=True,
                            noun="pairs archive", field="pairs")
        assert err.value.field == "pairs" and (err.value.code == "archive_too_large" or not any(dest.iterdir()))
        return err.value.code

    assert refused(zipped({"../x.png": b"1"})) == "archive_unsafe"
    assert refused(zipped({"/x.png": b"1"})) == "archive_unsafe"
    assert refused(zipped({f"view1/{i}.png": b"1" for i in range(5)})) == "archive_invalid"
    assert refused(zipped({"view1/a.png": b"1" * 2000})) == "archive_too_large"
    good = tmp_path / "good"
    good.mkdir()
    extract_archive(zipped({"set/view1/a.png": b"1", "set/view2/a.png": b"2"}), good, 1000, 4, zip_ok=True)
    assert (good / "set" / "view2" / "a.png").read_bytes() == b"2"  # no folder stripped without strip_top


def test_add_bundle_dir_verifies_and_copies(tmp_path):
    """The registry on its own (what a finished job calls): a folder is verified, copied in,
    and the source is left as it was; a changed file is refused."""
    from service.registry import Registry

    reg = Registry(tmp_path / "data", shipped_dir=SHIPPED, keep=5)
    reg.open()
    assert reg.engine is not None and reg.engine.bundle_id == shipped_bundle().name
    variant(tmp_path, "from-a-job", 1.0)
    entry = reg.add_bundle_dir(tmp_path / "from-a-job")
    assert entry.bundle_id == "from-a-job" and (tmp_path / "from-a-job" / MANIFEST).is_file()
    assert reg.ids()[-1] == "from-a-job"
    variant(tmp_path, "bad-job", 1.0, tamper=True)
    with pytest.raises(RegistryError) as err:
        reg.add_bundle_dir(tmp_path / "bad-job")
    assert err.value.code == "bundle_invalid" and "model.onnx" in err.value.message
    assert "bad-job" not in reg.ids()


def test_a_bundle_changed_on_disk_is_never_activated(tmp_path):
    from handpose.bundle import BundleError
    from service.registry import Registry

    reg = Registry(tmp_path / "data", shipped_dir=SHIPPED, keep=5)
    reg.open()
    old = reg.engine
    variant(tmp_path, "edited", 1.0)
    variant(tmp_path, "damaged", 1.0)
    for name in ("edited", "damaged"):
        reg.add_bundle_dir(tmp_path / name)
    stored = reg.data_dir / "bundles"
    manifest = json.loads((stored / "edited" / MANIFEST).read_text())
    manifest["reference_bone_mm"] += 1.0  # a valid manifest, but not the one registered
    (stored / "edited" / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(RegistryError) as err:
        reg.activate("edited")
    assert err.value.code == "bundle_invalid"
    model = stored / "damaged" / "model.onnx"
    model.write_bytes(model.read_bytes()[:-10])
    with pytest.raises(BundleError):
        reg.activate("damaged")
    assert reg.engine is old and reg.pointer().active == shipped_bundle().name and reg.pointer().previous is None
