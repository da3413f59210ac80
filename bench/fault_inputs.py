"""Hostile inputs for bench/faults.py: which files of a source layout are of which kind, and
the damage hypothesis may do to each (issue 53). Every mutation works on a copy of a valid
scene, is drawn from hypothesis strategies (so a failing example shrinks and replays from
its seed), and says what it did in one line that names the file.

A mutation is ``must_detect`` when no reader could use the damaged file as it is (a file
gone, bytes that are no longer an image, a pose that is not a rigid motion): a build that
then exits 0 without recording a skip has lost something silently. The others (a flipped
byte in a JPEG, which has no checksum; a digit changed in a pose that stays rigid; lines
reordered) may leave a valid input, and a build that accepts them is right to.
"""

from __future__ import annotations

import re
import zipfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from hypothesis import strategies as st

#: Files of a scene that no reader opens (the synthetic truth): never mutated.
NOT_INPUT = re.compile(r"(mesh\.ply|synth\.json|SOURCE\.txt|/pc/\d+\.ply)$")


def kind_of(rel: str) -> str | None:
    """The file kind of a scene file by its path relative to the root (None: not an input)."""
    n = rel.lower()
    if NOT_INPUT.search(rel):
        return None
    if n.endswith(".zip"):
        return "zip"
    if n.endswith(".sens"):
        return "sens"
    if n.endswith("scene.toml"):
        return "scene.toml"
    if re.search(r"(testsplit|trainsplit|split)\.txt$", n):
        return "split"
    if re.search(r"(info\.txt|intrinsic_\w+\.txt|extrinsic_\w+\.txt)$", n):
        return "calibration"
    if re.search(r"(^|/)(rgb|depth|groundtruth)\.txt$", n):
        return "timestamps"
    if re.search(r"(\.pose\.txt|/pose/\d+\.txt|\.pose)$", n):
        return "pose"
    if re.search(r"(depth\.png|/depth/[\d.]+\.png)$", n):
        return "depth"
    if re.search(r"(color\.(png|jpg)|/color/\d+\.jpg|/rgb/[\d.]+\.png)$", n):
        return "color"
    return None


def input_files(root: Path, scene: str) -> dict[str, list[str]]:
    """Kind -> the input files of ``scene`` under ``root`` of that kind (paths relative to
    ``root``, sorted; the other scans of a ScanNet root are not read by its build)."""
    kinds: dict[str, list[str]] = {}
    for p in sorted(root.rglob("*")):
        if p.is_file():
            rel = p.relative_to(root).as_posix()
            if rel.split("/")[0] not in (scene, f"{scene}.zip"):
                continue
            k = kind_of(rel)
            if k:
                kinds.setdefault(k, []).append(rel)
    return kinds


@dataclass(frozen=True)
class Mutation:
    """What was done: ``name`` of the mutation, the file it hit (relative to the root), the
    names an error about it may use to name it, and whether a reader must notice."""
    name: str
    file: str
    detail: str
    names: tuple[str, ...]
    must_detect: bool

    def line(self) -> str:
        return f"{self.name} {self.file} ({self.detail})"


# --- the byte-level damage any file can take --------------------------------------------------

def _truncate(p: Path, data: st.DataObject) -> str:
    raw = p.read_bytes()
    n = data.draw(st.integers(0, max(len(raw) - 1, 0)), label="keep bytes")
    p.write_bytes(raw[:n])
    return f"cut to {n} of {len(raw)} bytes"


def _zero(p: Path, data: st.DataObject) -> str:
    p.write_bytes(b"")
    return "0 bytes"


def _flip(p: Path, data: st.DataObject) -> str:
    raw = bytearray(p.read_bytes())
    if not raw:
        return "empty, nothing flipped"
    i = data.draw(st.integers(0, len(raw) - 1), label="byte")
    v = data.draw(st.integers(1, 255), label="xor")
    raw[i] ^= v
    p.write_bytes(bytes(raw))
    return f"byte {i} xor {v}"


def _missing(p: Path, data: st.DataObject) -> str:
    p.unlink()
    return "deleted"


def _text(p: Path, data: st.DataObject) -> str:
    s = data.draw(st.text(max_size=40), label="text")
    p.write_bytes(s.encode("utf-8", "surrogatepass"))
    return f"replaced by the text {s!r}"


# --- images ------------------------------------------------------------------------------------

HEADERS = {"png": b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR",
           "jpeg": b"\xff\xd8\xff\xe0\x00\x10JFIF\x00",
           "gif": b"GIF89a\x01\x00\x01\x00\x80\x00\x00", "html": b"<html><body>404"}


def _other_header(p: Path, data: st.DataObject) -> str:
    own = "jpeg" if p.suffix.lower() == ".jpg" else "png"
    name = data.draw(st.sampled_from(sorted(k for k in HEADERS if k != own)), label="header")
    raw = p.read_bytes()
    head = HEADERS[name]
    p.write_bytes(head + raw[len(head):])
    return f"header of a {name} file"


def _read_any(p: Path) -> np.ndarray:
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    assert img is not None, p  # a valid scene's own image
    return img


def _write_image(p: Path, img: np.ndarray) -> None:
    ok, buf = cv2.imencode(p.suffix, img)
    assert ok, p
    p.write_bytes(buf.tobytes())


def _bit_depth(p: Path, data: st.DataObject) -> str:
    img = _read_any(p)
    if img.dtype == np.uint16:
        _write_image(p, (img >> 8).astype(np.uint8))
        return "16-bit written as 8-bit"
    if p.suffix.lower() == ".jpg":  # JPEG holds 8 bits: a 16-bit PNG under the JPEG's name
        ok, buf = cv2.imencode(".png", img.astype(np.uint16) * 257)
        p.write_bytes(buf.tobytes())
        return "a 16-bit PNG under the name"
    _write_image(p, img.astype(np.uint16) * 257)
    return "8-bit written as 16-bit"


def _image_size(p: Path, data: st.DataObject) -> str:
    img = _read_any(p)
    w = data.draw(st.integers(1, 2 * img.shape[1]), label="width")
    h = data.draw(st.integers(1, 2 * img.shape[0]), label="height")
    if (h, w) == img.shape[:2]:
        w += 1
    _write_image(p, cv2.resize(img, (w, h), interpolation=cv2.INTER_NEAREST))
    return f"{img.shape[1]}x{img.shape[0]} resized to {w}x{h}"


def _channels(p: Path, data: st.DataObject) -> str:
    img = _read_any(p)
    if img.ndim == 3:
        _write_image(p, img[:, :, 0])
        return "colour written as one channel"
    _write_image(p, np.dstack([img] * 3))
    return "one channel written as three"


# --- poses -------------------------------------------------------------------------------------

def _numbers(p: Path) -> list[str]:
    return p.read_text().split()


def _pose_matrix_file(p: Path) -> bool:
    """7-Scenes / 12-Scenes / ScanNet poses: 16 numbers; RGB-D Scenes v2 .pose: 7 per line."""
    return p.suffix == ".txt"


def _pose_value(p: Path, data: st.DataObject) -> str:
    words = _numbers(p)
    i = data.draw(st.integers(0, len(words) - 1), label="number")
    v = data.draw(st.sampled_from(["nan", "inf", "-inf", "1e308", "1e-320"]), label="value")
    words[i] = v
    p.write_text(" ".join(words) + "\n")
    return f"number {i} set to {v}"


def _pose_non_rigid(p: Path, data: st.DataObject) -> str:
    if not _pose_matrix_file(p):
        return _pose_value(p, data)
    T = np.array([float(w) for w in _numbers(p)]).reshape(4, 4)
    how = data.draw(st.sampled_from(["scale", "shear", "singular", "last-row"]), label="how")
    if how == "scale":
        T[:3, :3] *= data.draw(st.floats(1.05, 10.0), label="scale")
    elif how == "shear":
        T[0, 1] += data.draw(st.floats(0.1, 2.0), label="shear")
    elif how == "singular":
        T[data.draw(st.integers(0, 2), label="row"), :3] = 0.0
    else:
        T[3] = [0.0, 0.0, 0.5, 1.0]
    p.write_text("\n".join(" ".join(f"{v:.9g}" for v in r) for r in T) + "\n")
    return how


def _pose_too_few(p: Path, data: st.DataObject) -> str:
    words = _numbers(p)
    keep = data.draw(st.integers(0, len(words) - 1), label="numbers kept")
    p.write_text(" ".join(words[:keep]) + "\n")
    return f"{keep} of {len(words)} numbers"


# --- tables of lines (timestamps, splits, calibration) ----------------------------------------

def _lines_shuffled(p: Path, data: st.DataObject) -> str:
    lines = p.read_text().splitlines()
    body = [i for i, line in enumerate(lines) if line.strip() and not line.startswith("#")]
    if len(body) < 2:
        return "fewer than 2 lines, unchanged"
    order = data.draw(st.permutations(body), label="order")
    new = list(lines)
    for i, j in zip(body, order, strict=True):
        new[i] = lines[j]
    p.write_text("\n".join(new) + "\n")
    return "data lines reordered"


def _line_garbled(p: Path, data: st.DataObject) -> str:
    lines = p.read_text().splitlines() or [""]
    i = data.draw(st.integers(0, len(lines) - 1), label="line")
    lines[i] = data.draw(st.sampled_from(["x y z", "1 2", "nan nan nan", "seq-99",
                                          "sequence99", "\u00e9\u00e8 \u4e2d",
                                          "1e999 0 0 0"]), label="garbage")
    p.write_text("\n".join(lines) + "\n")
    return f"line {i} replaced by {lines[i]!r}"


# --- archives ----------------------------------------------------------------------------------

def _zip_evil_member(p: Path, data: st.DataObject) -> str:
    name = data.draw(st.sampled_from(["../escape.txt", "/etc/escape.txt", "seq-01/../../x.png",
                                      "C:\\escape.txt"]), label="member")
    with zipfile.ZipFile(p, "a") as z:
        z.writestr(name, b"outside")
    return f"a member named {name!r}"


def _zip_member_dropped(p: Path, data: st.DataObject) -> str:
    tmp = p.with_name(p.name + ".rewrite")
    with zipfile.ZipFile(p) as z:
        members = z.infolist()
        drop = data.draw(st.integers(0, len(members) - 1), label="member")
        with zipfile.ZipFile(tmp, "w") as out:
            for k, m in enumerate(members):
                if k != drop:
                    out.writestr(m, z.read(m.filename))
    tmp.replace(p)
    return f"member {members[drop].filename} dropped"


# --- scene.toml --------------------------------------------------------------------------------

def _toml_odd_type(p: Path, data: st.DataObject) -> str:
    lines = p.read_text().splitlines()
    keyed = [i for i, line in enumerate(lines) if "=" in line and not line.startswith("#")]
    i = data.draw(st.sampled_from(keyed), label="line")
    key = lines[i].split("=", 1)[0].strip()
    value = data.draw(st.sampled_from(['"text"', "-1", "0", "1e400", "[]", "[[1, 2], [3]]",
                                       "true", '{ a = 1 }', "nan"]), label="value")
    lines[i] = f"{key} = {value}"
    p.write_text("\n".join(lines) + "\n")
    return f"{key} = {value}"


def _toml_long_name(p: Path, data: st.DataObject) -> str:
    text = p.read_text()
    m = re.search(r'sequences = \["([^"]+)"', text)
    assert m, p
    old = m.group(1)
    new = data.draw(st.sampled_from(["\u00e9t\u00e9-\u4e2d\u6587", "a" * 300, "seq/../../up",
                                     "seq 01", "\u0000x", "CON"]), label="name")
    folder = p.parent / old
    moved = data.draw(st.booleans(), label="folder renamed too")
    if moved and "/" not in new and "\u0000" not in new and len(new) < 255:
        folder.rename(p.parent / new)
    p.write_text(text.replace(f'"{old}"', f'"{new}"'))
    return f"sequence {old} named {new[:20]!r}{'...' if len(new) > 20 else ''}" + \
        (" (folder renamed)" if moved else "")


def _toml_key_missing(p: Path, data: st.DataObject) -> str:
    lines = p.read_text().splitlines()
    keyed = [i for i, line in enumerate(lines) if "=" in line and not line.startswith("#")]
    i = data.draw(st.sampled_from(keyed), label="line")
    key = lines.pop(i).split("=", 1)[0].strip()
    p.write_text("\n".join(lines) + "\n")
    return f"{key} removed"


#: kind -> (mutation name, function, must_detect). Byte-level damage applies to every kind.
GENERIC = [("missing", _missing, True), ("zero-bytes", _zero, True),
           ("truncated", _truncate, False), ("flipped-byte", _flip, False)]
BY_KIND = {
    "color": [("other-header", _other_header, True), ("bit-depth", _bit_depth, False),
              ("image-size", _image_size, True), ("channels", _channels, False)],
    "depth": [("other-header", _other_header, True), ("bit-depth", _bit_depth, True),
              ("image-size", _image_size, True), ("channels", _channels, True)],
    "pose": [("non-finite", _pose_value, False), ("non-rigid", _pose_non_rigid, True),
             ("too-few-numbers", _pose_too_few, True), ("text", _text, False)],
    "timestamps": [("out-of-order", _lines_shuffled, False), ("garbled-line", _line_garbled,
                                                              False)],
    "split": [("garbled-line", _line_garbled, False), ("text", _text, False)],
    "calibration": [("garbled-line", _line_garbled, False), ("text", _text, False)],
    "zip": [("evil-member", _zip_evil_member, False), ("member-dropped", _zip_member_dropped,
                                                         False)],
    "sens": [],
    "scene.toml": [("odd-type", _toml_odd_type, False), ("odd-name", _toml_long_name, False),
                   ("key-missing", _toml_key_missing, False)],
}
# Of the byte-level damage, what a reader must notice per kind: a truncated or zero-byte
# PNG, pose or archive cannot be read whole; a truncated JPEG's missing tail is padded by
# the decoder (OpenCV warns, no error), so it is only a "may".
MUST_DETECT_TRUNCATED = {"depth", "pose", "zip", "sens", "scene.toml"}


def mutate(root: Path, scene: str, data: st.DataObject) -> Mutation:
    """Damage one input file of ``scene`` under ``root`` (drawn from ``data``)."""
    files = input_files(root, scene)
    kind = data.draw(st.sampled_from(sorted(files)), label="kind")
    rel = data.draw(st.sampled_from(files[kind]), label="file")
    choices = GENERIC + BY_KIND[kind]
    name, fn, must = data.draw(st.sampled_from(choices), label="mutation")
    if name == "truncated":
        must = kind in MUST_DETECT_TRUNCATED or rel.endswith(".png")
    if name == "zero-bytes" and kind in ("split", "timestamps"):
        must = False  # an empty split list or table is an empty sequence list: a clear error
        # or a recorded empty build both count; judged by the exit rule alone
    path = root / rel
    detail = fn(path, data)
    p = Path(rel)
    names = (p.name, p.parent.name) if p.parent.name else (p.name,)
    return Mutation(name=name, file=rel, detail=detail, names=names, must_detect=must)


def empty_sequence(root: Path, scene: str, data: st.DataObject) -> Mutation | None:
    """Every frame file of one sequence folder deleted (the folder kept); None where the
    layout has no per-sequence frame folders."""
    frames = input_files(root, scene).get("depth", [])
    folders = sorted({Path(f).parent.as_posix() for f in frames})
    if not folders:
        return None
    folder = data.draw(st.sampled_from(folders), label="sequence folder")
    for f in (root / folder).iterdir():
        if f.is_file():
            f.unlink()
    return Mutation(name="empty-sequence", file=folder, detail="every file deleted",
                    names=(Path(folder).name, Path(folder).parent.name), must_detect=True)
