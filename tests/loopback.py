"""A mirror on the loopback address for the download tests: files by name, HTTP range
requests, and the faults a real server has (a dropped connection, a 404, no range support).
Nothing in the tests that use it reaches outside the machine."""

from __future__ import annotations

import re
import threading
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer


@dataclass
class Mirror:
    """``files``: name -> bytes served at ``/name``. ``drop_after``: name -> bytes after
    which the connection is cut (``drops`` times, then served whole). ``ranges``: honour
    Range requests. ``requests``: (name, first byte asked for) of every GET."""
    files: dict[str, bytes]
    drop_after: dict[str, int] = field(default_factory=dict)
    drops: int = 1
    ranges: bool = True
    requests: list[tuple[str, int]] = field(default_factory=list)

    def __enter__(self) -> Mirror:
        mirror = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args) -> None:  # quiet
                pass

            def do_GET(self) -> None:  # noqa: N802 - http.server's name
                mirror.serve(self)

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()
        return self

    def __exit__(self, *exc) -> None:
        self.server.shutdown()
        self.server.server_close()

    def serve(self, h: BaseHTTPRequestHandler) -> None:
        name = h.path.lstrip("/")
        m = re.match(r"bytes=(\d+)-$", h.headers.get("Range", ""))
        start = int(m.group(1)) if m and self.ranges else 0
        self.requests.append((name, start))
        if name not in self.files:
            h.send_error(404, "Not Found")
            return
        data = self.files[name]
        if start >= len(data) and start:
            h.send_response(416)
            h.send_header("Content-Range", f"bytes */{len(data)}")
            h.end_headers()
            return
        h.send_response(206 if start else 200)
        if start:
            h.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
        h.send_header("Content-Length", str(len(data) - start))
        h.end_headers()
        body = data[start:]
        cut = self.drop_after.get(name)
        if cut is not None and self.drops > 0 and cut - start < len(body):
            self.drops -= 1
            h.wfile.write(body[:max(cut - start, 0)])
            h.wfile.flush()
            h.close_connection = True
            return
        h.wfile.write(body)


# --- archives in each source's layout, as a mirror of the real ones would hold them --------

def zip_of(folder, arc_prefix: str) -> bytes:
    """A zip of every file under ``folder``, each named ``arc_prefix/<path in folder>``."""
    import io
    import zipfile
    from pathlib import Path

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for p in sorted(Path(folder).rglob("*")):
            if p.is_file():
                z.write(p, f"{arc_prefix}/{p.relative_to(folder).as_posix()}")
    return buf.getvalue()


def tgz_of(folder) -> bytes:
    """A .tgz holding ``folder`` under its own name (a TUM sequence's archive)."""
    import io
    import tarfile
    from pathlib import Path

    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as t:
        t.add(folder, arcname=Path(folder).name)
    return buf.getvalue()


def source_archives(source: str, scene: str, tmp) -> dict[str, bytes]:
    """File name -> bytes of a small stand-in for ``scene``'s archive(s) of ``source``."""
    from pathlib import Path

    from p2data.config import SynthConfig
    from p2data.synth import synth_scene
    from p2data.synth.layouts import pack_7scenes_zip

    tmp = Path(tmp) / source / scene.replace("/", "_")
    if source == "7scenes":  # six sequences of 3 frames, chess's split files
        synth_scene(SynthConfig(out_dir=tmp, scene=scene, num_sequences=6,
                                frames_per_sequence=3, seed=0, num_test_sequences=2))
        (tmp / scene / "TrainSplit.txt").write_text("sequence1\r\nsequence2\r\nsequence4\r\n"
                                                    "sequence6\r\n")
        (tmp / scene / "TestSplit.txt").write_text("sequence3\r\nsequence5\r\n")
        return {f"{scene}.zip": pack_7scenes_zip(tmp / scene, tmp / f"{scene}.zip")
                .read_bytes()}
    if source == "tum":  # the real sample of tests/data
        return {f"{scene}.tgz": tgz_of(Path(__file__).parent / "data/real_tum" / scene)}
    if source == "rgbdscenes":  # the release in its two archives, imgs and pc
        synth_scene(SynthConfig(out_dir=tmp, scene=scene, num_sequences=3,
                                frames_per_sequence=3, seed=5, layout="rgbdscenes"))
        return {f"{scene}_{part}.zip": zip_of(tmp / scene / part, f"{scene}/{part}")
                for part in ("imgs", "pc")}
    if source == "12scenes":  # one apartment holding one room
        synth_scene(SynthConfig(out_dir=tmp, scene="room", num_sequences=2,
                                frames_per_sequence=3, seed=3, layout="12scenes"))
        return {f"{scene}.zip": zip_of(tmp / "room", f"{scene}/kitchen")}
    raise ValueError(f"no stand-in archive for {source}")
