"""Image retrieval lists for localisation: hloc's pairs format read against our shards.

A pairs file has one ``query database`` pair of image names per line, best first for each
query (as hloc writes ``pairs-query-netvlad10.txt``); names are relative to the scene, as
the shards store them (``seq-03/frame-000000.color.png``), or start with the scene
(``chess/seq-03/frame-000000.color.png``) where the query shards hold several scenes.
Blank lines and lines starting with '#' are skipped. A query's map candidates are the map
fragments that hold (were fused from) its top-k retrieved database images, in rank order.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

from p2data import features as ff
from p2data import schema
from p2data.errors import InputError

#: ``--retrieval`` value of the ground-truth overlap retrieval (an oracle).
ORACLE = "oracle"


class RetrievalError(InputError):
    """A pairs file that does not fit the shards (the message names the file, the line and
    the image)."""


def image_names(shards: list[Path]) -> dict[tuple[str, str], tuple[str, str, int]]:
    """(scene, image name) -> (image key, sequence, frame) of every image of the shards."""
    out = {}
    for p in shards:
        with schema.ShardReader(p) as r:
            scene, seq = str(r.attrs["scene"]), str(r.attrs["sequence"])
            t = r.pair_table()
        for name, frame in zip(t["image_name"], t["frame"], strict=True):
            out[(scene, name)] = (ff.image_key(scene, seq, int(frame)), seq, int(frame))
    return out


class _Names:
    """The images of some shards, found by name in one dictionary look-up: a name relative
    to the scene (``seq-03/frame-000000.color.png``) or with the scene in front."""

    def __init__(self, names: dict[tuple[str, str], tuple[str, str, int]]) -> None:
        self.by_name: dict[str, list[tuple[str, tuple[str, str, int]]]] = defaultdict(list)
        for (sc, n), v in names.items():
            self.by_name[n].append((sc, v))
            full = f"{sc}/{n}"
            if full != n:
                self.by_name[full].append((sc, v))

    def hits(self, name: str, scene: str | None) -> list[tuple[str, tuple[str, str, int]]]:
        out = []
        for sc, v in self.by_name.get(name, ()):
            if (scene is None or sc == scene) and (sc, v) not in out:
                out.append((sc, v))
        return out


def _resolve(name: str, names: _Names, scene: str | None, where: str) -> tuple[str, str, int]:
    """An image by its name relative to the scene (within ``scene`` when given) or with the
    scene in front."""
    hits = names.hits(name, scene)
    if len(hits) == 1:
        return hits[0][1]
    if not hits:
        raise RetrievalError(f"{where}: {name} is not an image of the "
                             f"{'query' if scene is None else 'map'} shards"
                             f"{'' if scene is None else f' of scene {scene}'}: give names "
                             "relative to the scene, as the shards store them "
                             "(p2data inspect lists them), or build the shards it names")
    raise RetrievalError(f"{where}: {name} is in several scenes "
                         f"({', '.join(sorted(sc for sc, _ in hits))}): put the scene in "
                         "front of the name")


def read_pairs(path: Path, queries: dict, database: dict) -> dict[str, list[str]]:
    """Query image key -> database image keys, best first, from an hloc pairs file (each
    name found with one dictionary look-up: a 7-Scenes test split's 17,000 queries x 10 read
    in seconds).

    Args:
        queries / database: :func:`image_names` of the query and map shards.

    Raises:
        RetrievalError: a line that is not two names, or a name the shards lack (the
            message names the line and the image).
    """
    scene_of = {v[0]: sc for (sc, _), v in queries.items()}
    qnames, dbnames = _Names(queries), _Names(database)
    ranked: dict[str, list[str]] = defaultdict(list)
    seen: dict[str, set[str]] = defaultdict(set)
    text = Path(path).read_text(encoding="utf-8")
    for k, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        where = f"{path}:{k}"
        parts = line.split()
        if len(parts) != 2:
            raise RetrievalError(f"{where}: expected 'query database' (two image names), "
                                 f"got {line!r}")
        q = _resolve(parts[0], qnames, None, where)[0]
        db = _resolve(parts[1], dbnames, scene_of[q], where)[0]
        if db not in seen[q]:
            seen[q].add(db)
            ranked[q].append(db)
    return dict(ranked)


def fragments_holding(database: dict, fragments) -> dict[str, list[str]]:
    """Database image key -> keys of the map fragments fused from that frame.

    Args:
        fragments: map fragments with ``key`` and ``ref`` ((scene, sequence, first frame,
            last frame)).
    """
    by_seq: dict[tuple[str, str], list[tuple[int, int, str]]] = defaultdict(list)
    for fr in fragments:
        scene, seq, first, last = fr.ref
        by_seq[(scene, seq)].append((first, last, fr.key))
    return {key: [k for a, b, k in by_seq.get((scene, seq), []) if a <= frame <= b]
            for (scene, _), (key, seq, frame) in database.items()}
