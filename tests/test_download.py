"""`p2data download` against a mirror on the loopback address (tests/loopback.py), serving
small archives made here in each source's layout: a whole download, one cut midway and
resumed, a server that keeps dropping, a 404, a corrupted byte, a wrong size, a digest
that changed since the lock, a full disk, archives that would unpack outside, and Python's
own http.server as a mirror. The registry's real URLs are checked for shape only."""

from __future__ import annotations

import io
import json
import subprocess
import tarfile
import threading
import zipfile
from functools import partial
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import urlparse

import pytest
from click.testing import CliRunner

from p2data.stages import download as dl
from p2data.synth.layouts import pack_7scenes_zip
from p2data_cli.main import main
from tests.loopback import Mirror, source_archives, tgz_of

REPO = Path(__file__).parents[1]


@pytest.fixture(scope="module")
def stairs_zip(real_root, tmp_path_factory) -> bytes:
    """The real stairs sample packed as Microsoft ships a scene (stairs.zip)."""
    out = tmp_path_factory.mktemp("zips") / "stairs.zip"
    return pack_7scenes_zip(real_root / "stairs", out).read_bytes()


@pytest.fixture(scope="module")
def tum_tgz() -> bytes:
    """The real TUM sample as the benchmark ships a sequence (a .tgz of its folder)."""
    return tgz_of(REPO / "tests/data/real_tum/rgbd_dataset_freiburg1_xyz")


def run(*args: str):
    return CliRunner().invoke(main, ["download", *args])


def one_line(r, *parts: str) -> str:
    """Exit 2 with one error line holding ``parts``; no traceback."""
    assert r.exit_code == 2, r.output
    errors = [line for line in r.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in r.output, r.output
    for p in parts:
        assert p in errors[0], errors[0]
    return errors[0]


def test_a_whole_download_is_verified_pinned_and_read_in_place(stairs_zip, tmp_path):
    root = tmp_path / "data"
    with Mirror({"stairs.zip": stairs_zip}) as m:
        r = run("7scenes", "--scene", "stairs", "--root", str(root), "--mirror", m.url)
        assert r.exit_code == 0, r.output
        assert (root / "7scenes/stairs.zip").read_bytes() == stairs_zip
        lock = json.loads((root / "downloads.lock").read_text())["files"]
        assert lock["7scenes/stairs.zip"]["sha256"] == dl.sha256(root / "7scenes/stairs.zip")
        assert "seq-01: 497 frames missing" in r.output  # check-dataset's verdict
        assert " MB/s, " in r.output and " s left" in r.output  # progress on stderr
        assert not [p for p in (root / "7scenes").iterdir() if p.name.startswith(".")]
        # a re-run fetches nothing: the file is checked against the lock
        asked = len(m.requests)
        r = run("7scenes", "--scene", "stairs", "--root", str(root), "--mirror", m.url)
        assert r.exit_code == 0 and len(m.requests) == asked, r.output
    r = CliRunner().invoke(main, ["-q", "build-pairs", "--root", str(root / "7scenes"),
                                  "--scene", "stairs", "--split", "all", "--out",
                                  str(tmp_path / "out")])
    assert r.exit_code == 0, r.output  # the zip as fetched is what build-pairs reads


def test_a_download_cut_midway_resumes_where_it_stopped(stairs_zip, tmp_path):
    cut = len(stairs_zip) // 3
    with Mirror({"stairs.zip": stairs_zip}, drop_after={"stairs.zip": cut}) as m:
        r = run("7scenes", "--scene", "stairs", "--root", str(tmp_path), "--mirror", m.url,
                "--backoff", "0")
        assert r.exit_code == 0, r.output
        assert m.requests == [("stairs.zip", 0), ("stairs.zip", cut)]  # a range request
    assert (tmp_path / "7scenes/stairs.zip").read_bytes() == stairs_zip


def test_a_server_that_keeps_dropping_leaves_a_part_the_next_run_resumes(stairs_zip,
                                                                          tmp_path):
    cut = len(stairs_zip) // 2
    with Mirror({"stairs.zip": stairs_zip}, drop_after={"stairs.zip": cut}, drops=99) as m:
        r = run("7scenes", "--scene", "stairs", "--root", str(tmp_path), "--mirror", m.url,
                "--retries", "2", "--backoff", "0")
        one_line(r, "after 3 tries", ".stairs.zip.part keeps", "re-run to resume")
        assert not (tmp_path / "7scenes/stairs.zip").exists()  # a part is never the file
        assert (tmp_path / "7scenes/.stairs.zip.part").stat().st_size == cut
        m.drops = 0
        r = run("7scenes", "--scene", "stairs", "--root", str(tmp_path), "--mirror", m.url)
        assert r.exit_code == 0, r.output
        assert m.requests[-1] == ("stairs.zip", cut)
    assert (tmp_path / "7scenes/stairs.zip").read_bytes() == stairs_zip


def test_a_missing_file_is_one_line_naming_the_url(tmp_path):
    with Mirror({}) as m:
        r = run("7scenes", "--scene", "chess", "--root", str(tmp_path), "--mirror", m.url)
        one_line(r, f"{m.url}/chess.zip", "HTTP 404", "--mirror")
    assert not list(tmp_path.rglob("*.zip"))


def test_a_corrupted_byte_is_caught_by_the_crc_and_fetched_again(stairs_zip, tmp_path):
    bad = bytearray(stairs_zip)
    with zipfile.ZipFile(io.BytesIO(stairs_zip)) as z:
        info = z.infolist()[0]
        bad[info.header_offset + 30 + len(info.filename) + len(info.extra) + 10] ^= 0xFF
    with Mirror({"stairs.zip": bytes(bad)}) as m:
        r = run("7scenes", "--scene", "stairs", "--root", str(tmp_path), "--mirror", m.url)
        one_line(r, "stairs.zip", "re-run to fetch it again")
        assert not list((tmp_path / "7scenes").iterdir())  # nothing kept, nothing pinned
        assert not (tmp_path / "downloads.lock").exists()
        m.files["stairs.zip"] = stairs_zip
        r = run("7scenes", "--scene", "stairs", "--root", str(tmp_path), "--mirror", m.url)
        assert r.exit_code == 0, r.output


def test_a_size_other_than_the_registry_s_is_refused(stairs_zip, tmp_path, monkeypatch):
    reg = dl.registry()
    reg["7scenes"]["archives"]["stairs"]["size_bytes"] = len(stairs_zip) + 1
    monkeypatch.setattr(dl, "registry", lambda: reg)
    with Mirror({"stairs.zip": stairs_zip}) as m:
        r = run("7scenes", "--scene", "stairs", "--root", str(tmp_path), "--mirror", m.url)
        one_line(r, f"{len(stairs_zip)} bytes, the registry expects {len(stairs_zip) + 1}")
    assert not list((tmp_path / "7scenes").iterdir())


def test_a_digest_that_changed_since_the_lock_is_refused(stairs_zip, tmp_path):
    with Mirror({"stairs.zip": stairs_zip}) as m:
        assert run("7scenes", "--scene", "stairs", "--root", str(tmp_path), "--mirror",
                   m.url).exit_code == 0
        # another machine's copy, or a new release under the same name
        other = io.BytesIO()
        with zipfile.ZipFile(io.BytesIO(stairs_zip)) as z, zipfile.ZipFile(other, "w") as o:
            for info in z.infolist()[:-1]:
                o.writestr(info, z.read(info))
        m.files["stairs.zip"] = other.getvalue()
        (tmp_path / "7scenes/stairs.zip").unlink()
        r = run("7scenes", "--scene", "stairs", "--root", str(tmp_path), "--mirror", m.url)
        one_line(r, "7scenes/stairs.zip: sha256", "differs from", "downloads.lock")
    assert not (tmp_path / "7scenes/stairs.zip").exists()


def _tmpfs(path: Path, size: int) -> bool:
    path.mkdir(parents=True)
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                          capture_output=True).returncode == 0


def test_a_full_disk_is_one_line_and_the_part_resumes(stairs_zip, tmp_path):
    disk = tmp_path / "disk"
    if not _tmpfs(disk, len(stairs_zip) // 2):
        pytest.skip("cannot mount a tmpfs here (needs root): the full-disk case is not run")
    try:
        with Mirror({"stairs.zip": stairs_zip}) as m:
            r = run("7scenes", "--scene", "stairs", "--root", str(disk), "--mirror", m.url)
            one_line(r, ".stairs.zip.part: cannot be written", "No space left", "resumes")
    finally:
        subprocess.run(["umount", str(disk)], capture_output=True)


def test_pythons_own_http_server_is_a_mirror(stairs_zip, tmp_path):
    # `python -m http.server` in a folder of archives: no range requests, so a part left
    # by an earlier run is fetched again whole
    (tmp_path / "mirror").mkdir()
    (tmp_path / "mirror/stairs.zip").write_bytes(stairs_zip)
    handler = partial(SimpleHTTPRequestHandler, directory=str(tmp_path / "mirror"))
    handler.log_message = lambda *a: None
    server = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        root = tmp_path / "data"
        (root / "7scenes").mkdir(parents=True)
        (root / "7scenes/.stairs.zip.part").write_bytes(stairs_zip[:1000])
        r = run("7scenes", "--scene", "stairs", "--root", str(root), "--mirror",
                f"http://127.0.0.1:{server.server_address[1]}")
        assert r.exit_code == 0, r.output
    finally:
        server.shutdown()
        server.server_close()
    assert (root / "7scenes/stairs.zip").read_bytes() == stairs_zip


def test_a_tum_sequence_is_unpacked_where_build_pairs_reads_it(tum_tgz, tmp_path):
    name = "rgbd_dataset_freiburg1_xyz"
    with Mirror({f"{name}.tgz": tum_tgz}) as m:
        r = run("tum", "--scene", name, "--root", str(tmp_path), "--mirror", m.url)
        assert r.exit_code == 0, r.output
    seq = tmp_path / "tum" / name
    assert (seq / "rgb.txt").exists() and len(list((seq / "rgb").iterdir())) == 5
    r = CliRunner().invoke(main, ["-q", "build-pairs", "--dataset", "tum", "--root",
                                  str(tmp_path / "tum"), "--scene", name, "--split", "all",
                                  "--frames-per-fragment", "1", "--out", str(tmp_path / "o")])
    assert r.exit_code == 0, r.output


def test_rgbd_scenes_two_archives_unpack_into_one_release(tmp_path):
    with Mirror(source_archives("rgbdscenes", "rgbd-scenes-v2", tmp_path / "src")) as m:
        r = run("rgbdscenes", "--root", str(tmp_path / "data"), "--mirror", m.url)
        assert r.exit_code == 0, r.output
    got = tmp_path / "data/rgbdscenes/rgbd-scenes-v2"
    assert (got / "imgs").is_dir() and (got / "pc").is_dir()
    assert "scene_01" in r.output  # check-dataset read the release


def test_a_12_scenes_apartment_unpacks_into_its_rooms(tmp_path):
    with Mirror(source_archives("12scenes", "apt1", tmp_path / "src")) as m:
        r = run("12scenes", "--scene", "apt1", "--root", str(tmp_path / "data"), "--mirror",
                m.url)
        assert r.exit_code == 0, r.output
    assert (tmp_path / "data/12scenes/apt1/kitchen/info.txt").exists()
    assert "apt1/kitchen" in r.output  # check-dataset found the room


def test_an_archive_whose_member_leaves_the_folder_is_refused(tum_tgz, tmp_path):
    name = "rgbd_dataset_freiburg1_xyz"
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as t:
        data = b"outside"
        info = tarfile.TarInfo("../escape.txt")
        info.size = len(data)
        t.addfile(info, io.BytesIO(data))
    with Mirror({f"{name}.tgz": buf.getvalue()}) as m:
        r = run("tum", "--scene", name, "--root", str(tmp_path / "r"), "--mirror", m.url)
        one_line(r, "would land outside")
    assert not (tmp_path / "escape.txt").exists() and not (tmp_path / "r/escape.txt").exists()


def test_scannet_says_how_to_obtain_it(tmp_path):
    one_line(run("scannet", "--root", str(tmp_path)), "terms of use",
             "scans/<scene0000_00>/<scene0000_00>.sens")


def test_list_prints_every_source_and_what_it_offers():
    r = run("--list")
    assert r.exit_code == 0, r.output
    for source in ("7scenes", "tum", "rgbdscenes", "12scenes", "scannet"):
        assert source in r.output
    assert "chess" in r.output and "rgbd_dataset_freiburg1_xyz" in r.output
    assert "MSR-LA" in r.output  # each source's licence, from its own data_manifests file


def test_the_registry_s_urls_have_the_shape_of_their_source():
    """The real URLs are data: checked for shape, never fetched in the suite."""
    for source in ("7scenes", "tum", "rgbdscenes", "12scenes"):
        got = dl.archives(source)
        assert got and len({a.filename for a in got}) == len(got)
        for a in got:
            u = urlparse(a.url)
            assert u.scheme in ("http", "https") and u.netloc and u.path.endswith(
                (".zip", ".tgz")), a.url
        assert all(a.size_bytes is None or a.size_bytes > 0 for a in got)
    tum = {a.name: a.url for a in dl.archives("tum")}
    assert tum["rgbd_dataset_freiburg1_xyz"] == \
        "https://cvg.cit.tum.de/rgbd/dataset/freiburg1/rgbd_dataset_freiburg1_xyz.tgz"
    sevens = [a.name for a in dl.archives("7scenes")]
    assert sevens == ["chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs"]
    mirrored = dl.archives("7scenes", ("chess",), "http://lab-mirror/p2/")
    assert [a.url for a in mirrored] == ["http://lab-mirror/p2/chess.zip"]
    with pytest.raises(dl.InputError, match=r"no archive kitchen; it offers chess"):
        dl.archives("7scenes", ("kitchen",))
