"""`p2data download SOURCE`: the archives of a source (data_manifests/downloads.json), fetched
resumably (HTTP range requests into a hidden ``.NAME.part``; a part is never taken for a
whole file), verified (the expected size, every member's CRC, the sha256 pinned in
``<root>/downloads.lock`` on the first download and checked on every later one), renamed
when complete, unpacked where the source is read unpacked, then checked with
check-dataset's reader."""

from __future__ import annotations

import hashlib
import http.client
import json
import logging
import os
import shutil
import socket
import tarfile
import time
import urllib.error
import urllib.request
import zipfile
import zlib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path, PurePosixPath

from p2data import atomic
from p2data.config import DownloadConfig
from p2data.errors import DownloadError, InputError
from p2data.progress import ByteProgress

log = logging.getLogger(__name__)

LOCK = "downloads.lock"
CHUNK = 1 << 20
#: Failures worth another try (a dropped or stalled connection), not a 404 or a full disk.
RETRYABLE = (urllib.error.URLError, ConnectionError, TimeoutError, socket.timeout,
             http.client.IncompleteRead, http.client.RemoteDisconnected)


def registry() -> dict:
    """data_manifests/downloads.json: every source, its archives and where they go."""
    text = resources.files("p2data_manifests").joinpath("downloads.json").read_text("utf-8")
    return json.loads(text)["sources"]


@dataclass(frozen=True)
class Archive:
    """One file to fetch: its registry name, URL, file name, expected size (None: not
    recorded), how it unpacks and the folder it goes to under --root."""
    source: str
    name: str
    url: str
    filename: str
    size_bytes: int | None
    unpack: str
    folder: str

    @property
    def rel(self) -> str:
        """Its path under --root, as downloads.lock records it."""
        return f"{self.folder}/{self.filename}"


def archives(source: str, scenes: tuple[str, ...] = (), mirror: str | None = None
             ) -> list[Archive]:
    """The archives of ``source`` (those of ``scenes``, default all), from ``mirror``'s
    root when given. Raises InputError for an unknown source or scene, and for ScanNet
    (its terms of use: the error says how to obtain it and where to put it)."""
    reg = registry()
    if source not in reg:
        raise InputError(f"unknown source {source!r}: p2data download knows "
                         f"{', '.join(sorted(reg))} (p2data download --list)")
    s = reg[source]
    if "manual" in s:
        raise InputError(f"{source}: {s['manual']}")
    names = list(s["archives"])
    chosen = [a for a in names if not scenes or a in scenes or
              s["archives"][a].get("scene") in scenes]
    unknown = sorted(set(scenes) - set(chosen) - {s["archives"][a].get("scene") for a in names})
    if unknown:
        raise InputError(f"{source}: no archive {', '.join(unknown)}; it offers "
                         f"{', '.join(names)} (p2data download --list)")
    out = []
    for name in chosen:
        a = s["archives"][name]
        url = a.get("url") or s["url_pattern"].format(name=name, camera=_tum_camera(name))
        filename = PurePosixPath(url.split("?")[0]).name
        if mirror:
            url = mirror.rstrip("/") + "/" + filename
        out.append(Archive(source, name, url, filename, a.get("size_bytes"), s["unpack"],
                           s["folder"]))
    return out


def _tum_camera(name: str) -> str:
    """rgbd_dataset_freiburg1_xyz -> freiburg1 (the folder of its archive on the server)."""
    return name.split("_")[2]


# --- fetching ------------------------------------------------------------------------------


def _part(dest: Path) -> Path:
    return dest.with_name(f".{dest.name}.part")


def fetch(url: str, dest: Path, size_bytes: int | None, timeout_s: float, retries: int,
          backoff_s: float = 1.0) -> Path:
    """Download ``url`` into ``dest``'s hidden part file (``.DEST.part``), resumed by a
    range request where a part is there, retried with backoff on dropped or stalled
    connections and server errors; returns the part once its size is the server's (and
    the registry's). The caller verifies it and renames it to ``dest``."""
    part = _part(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    for attempt in range(retries + 1):
        try:
            _fetch_once(url, part, timeout_s)
            break
        except RETRYABLE as e:
            if isinstance(e, urllib.error.HTTPError) and e.code < 500:
                raise DownloadError(f"{url}: HTTP {e.code} {e.reason} (the registry's URL may "
                                    "have moved: pass --mirror URL, or fetch it by hand into "
                                    f"{dest})") from None
            if attempt == retries:
                raise DownloadError(f"{url}: {_why(e)} after {retries + 1} tries; {part.name} "
                                    f"keeps {_size(part)} bytes: re-run to resume") from None
            wait = backoff_s * 2 ** attempt
            log.warning("%s: %s; retrying in %.0f s (resuming at %d bytes)", url, _why(e),
                        wait, _size(part))
            time.sleep(wait)
    got = _size(part)
    if size_bytes is not None and got != size_bytes:
        part.unlink()
        raise DownloadError(f"{url}: {got} bytes, the registry expects {size_bytes} "
                            "(another file at this URL? check the mirror or the registry)")
    return part


def _why(e: BaseException) -> str:
    return str(getattr(e, "reason", "") or e or type(e).__name__)


def _size(p: Path) -> int:
    return p.stat().st_size if p.exists() else 0


def _fetch_once(url: str, part: Path, timeout_s: float) -> None:
    """One request, appending to ``part`` from its length, until the server's whole size
    (a connection that closes before is a ConnectionResetError: retried, resumed)."""
    have = _size(part)
    req = urllib.request.Request(url, headers={"Range": f"bytes={have}-"} if have else {})
    try:
        resp = urllib.request.urlopen(req, timeout=timeout_s)  # noqa: S310 - the registry's
    except urllib.error.HTTPError as e:
        if e.code == 416 and have and _content_range_total(e.headers.get("Content-Range")) \
                == have:
            return  # nothing after our bytes: the part is whole
        if e.code == 416:  # a part longer than the file: start again
            part.unlink()
            raise ConnectionResetError(f"the part was longer than the file ({have} bytes)") \
                from None
        raise
    with resp:
        if have and resp.status == 206:
            total = _content_range_total(resp.headers.get("Content-Range"))
            mode = "ab"
        else:  # a server without ranges sends it all again
            have, mode = 0, "wb"
            n = resp.headers.get("Content-Length")
            total = int(n) if n is not None else None
        _copy(resp, part, mode, have, total)
    got = _size(part)
    if total is not None and got < total:
        raise ConnectionResetError(f"the connection closed at {got} of {total} bytes")
    if total is not None and got > total:
        part.unlink()
        raise ConnectionResetError(f"{got} bytes arrived, the server announced {total}")


def _content_range_total(value: str | None) -> int | None:
    """'bytes 100-199/200' -> 200 (None where the total is '*' or absent)."""
    if not value or "/" not in value:
        return None
    tail = value.rsplit("/", 1)[1].strip()
    return int(tail) if tail.isdigit() else None


def _copy(resp, part: Path, mode: str, have: int, total: int | None) -> None:
    name = part.name.removeprefix(".").removesuffix(".part")
    with ByteProgress(name, total, have) as bar, open(part, mode) as f:
        while True:
            chunk = resp.read(CHUNK)
            if not chunk:
                break
            try:
                f.write(chunk)
                f.flush()
            except OSError as e:
                raise DownloadError(f"{part}: cannot be written ({e.strerror}); free space "
                                    "and re-run: the download resumes") from None
            bar.update(len(chunk))


# --- verifying -----------------------------------------------------------------------------


def verify_archive(path: Path, kind: str) -> int:
    """Read every member of a zip (``kind`` "zip") or tar archive once, each CRC checked (a
    zip's per member, a .tgz's gzip stream); returns the members. DownloadError names the
    first that fails."""
    try:
        if kind == "zip":
            with zipfile.ZipFile(path) as z:
                bad = z.testzip()
                if bad is not None:
                    raise DownloadError(f"{path}: member {bad} fails its CRC: the download is "
                                        "damaged; re-run to fetch it again")
                return len(z.infolist())
        with tarfile.open(path, "r:*") as t:
            n = 0
            for m in t:
                if m.isfile():
                    f = t.extractfile(m)
                    while f is not None and f.read(CHUNK):
                        pass
                n += 1
            return n
    except (zipfile.BadZipFile, tarfile.TarError, zlib.error, EOFError, OSError) as e:
        if isinstance(e, DownloadError):
            raise
        raise DownloadError(f"{path}: not a whole archive ({e}); re-run to fetch it "
                            "again") from None


def _kind(filename: str) -> str:
    return "zip" if filename.endswith(".zip") else "tar"


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(CHUNK), b""):
            h.update(block)
    return h.hexdigest()


def read_lock(root: Path) -> dict:
    p = root / LOCK
    if not p.exists():
        return {"format": "p2data.downloads-lock", "format_version": 1, "files": {}}
    try:
        doc = json.loads(p.read_text())
        doc["files"]  # noqa: B018 - the key this file must have
    except (ValueError, KeyError):
        raise DownloadError(f"{p}: not a downloads.lock written by p2data download; move it "
                            "away and re-run (the digests are pinned again)") from None
    return doc


def pin(root: Path, a: Archive, path: Path) -> str:
    """Check ``path``'s sha256 (the archive ``a``, still under its part name on a first
    download) against the lock, or pin it there."""
    lock = read_lock(root)
    digest, size = sha256(path), path.stat().st_size
    known = lock["files"].get(a.rel)
    if known is not None and known["sha256"] != digest:
        raise DownloadError(f"{root / a.rel}: sha256 {digest[:16]}... differs from "
                            f"{root / LOCK} ({known['sha256'][:16]}..., pinned "
                            f"{known['pinned']}): not the "
                            "file downloaded before; if the release changed, delete its "
                            "entry from the lock and re-run")
    if known is None:
        lock["files"][a.rel] = {"sha256": digest, "size_bytes": size, "url": a.url,
                                "pinned": time.strftime("%Y-%m-%d", time.gmtime())}
        atomic.write_json(root / LOCK, lock)
    return digest


# --- unpacking -----------------------------------------------------------------------------


def unpack(path: Path, into: Path) -> None:
    """Unpack ``path`` into ``into`` through a hidden temporary folder, each member checked
    to stay inside it; the folders it holds are moved into place at the end."""
    tmp = into / f".{path.name}.unpack"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        if path.suffix == ".zip":
            with zipfile.ZipFile(path) as z:
                for name in z.namelist():
                    _inside(path, name)
                z.extractall(tmp)
        else:
            with tarfile.open(path, "r:*") as t:
                for m in t.getmembers():
                    _inside(path, m.name)
                t.extractall(tmp, filter="data")
        for item in sorted(tmp.iterdir()):
            target = into / item.name
            if target.exists():
                _merge(item, target)
            else:
                os.replace(item, target)
    except OSError as e:
        raise DownloadError(f"{path}: cannot be unpacked into {into} ({e.strerror or e}); "
                            "free space and re-run") from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _inside(archive: Path, name: str) -> None:
    p = PurePosixPath(name.replace("\\", "/"))
    if p.is_absolute() or ".." in p.parts or (p.parts and ":" in p.parts[0]):
        raise DownloadError(f"{archive}: member {name!r} would land outside the folder; "
                            "the archive is not the release: delete it and re-run")


def _merge(src: Path, dst: Path) -> None:
    """Move ``src``'s files into the existing ``dst`` (two archives of one release, e.g.
    RGB-D Scenes v2's imgs and pc, unpack into one folder)."""
    if not (src.is_dir() and dst.is_dir()):
        os.replace(src, dst)
        return
    for item in src.iterdir():
        target = dst / item.name
        if target.exists() and item.is_dir():
            _merge(item, target)
        else:
            os.replace(item, target)


def unpacked_marker(into: Path, a: Archive) -> Path:
    return into / f".{a.filename}.unpacked"


# --- the command ---------------------------------------------------------------------------


def download(cfg: DownloadConfig) -> list[Path]:
    """Fetch, verify, pin and (where the source is read unpacked) unpack every archive of
    ``cfg``; returns the archives' paths. A re-run skips what is complete and pinned."""
    root = Path(cfg.root)
    done = []
    for a in archives(cfg.source, cfg.scenes, cfg.mirror):
        folder = root / a.folder
        dest = folder / a.filename
        if dest.exists():
            log.info("%s: here already; checking it", dest)
            members = verify_archive(dest, _kind(a.filename))
            digest = pin(root, a, dest)
        else:
            log.info("%s <- %s", dest, a.url)
            part = fetch(a.url, dest, a.size_bytes, cfg.timeout_s, cfg.retries, cfg.backoff_s)
            try:
                members = verify_archive(part, _kind(a.filename))
            except DownloadError:
                part.unlink()  # a whole file that is damaged: fetched again next time
                raise
            digest = pin(root, a, part)
            atomic.commit(part, dest)
        log.info("%s: %d members, each CRC checked; sha256 %s... (%s)", dest, members,
                 digest[:16], root / LOCK)
        if a.unpack != "none" and not unpacked_marker(folder, a).exists():
            unpack(dest, folder)
            atomic.write_text(unpacked_marker(folder, a), digest + "\n")
        done.append(dest)
    return done


def check_scenes(source: str, paths: list[Path]) -> tuple[str, ...]:
    """The scenes check-dataset looks at after a download: the fetched 7-Scenes scenes and
    TUM sequences, RGB-D Scenes v2's release, every 12-Scenes room found."""
    if source in ("7scenes", "tum"):
        return tuple(p.name.split(".")[0] for p in paths)
    if source == "rgbdscenes":
        return ("rgbd-scenes-v2",)
    return ()


def format_list() -> str:
    """What each source offers: its archives and sizes, its layout, licence and citation."""
    lines = []
    for source, s in registry().items():
        licence = _licence(s["manifest"])
        lines.append(f"{source}: {s['title']}")
        if "manual" in s:
            lines.append(f"  not downloaded by p2data: {s['manual']}")
        else:
            sizes = [a.get("size_bytes") for a in s["archives"].values()]
            known = sum(x for x in sizes if x)
            size = (f"{known / 1e9:.1f} GB" if all(sizes) else
                    "sizes not recorded: checked against the server's, pinned in "
                    "downloads.lock")
            lines.append(f"  archives ({size}): {', '.join(s['archives'])}")
            lines.append(f"  layout: {s['layout']}")
        lines.append(f"  licence: {licence.get('name', '?')}; cite: "
                     f"{licence.get('citation', '?')}")
    return "\n".join(lines)


def _licence(manifest: str) -> dict:
    text = resources.files("p2data_manifests").joinpath(manifest).read_text("utf-8")
    return json.loads(text).get("licence", {})
