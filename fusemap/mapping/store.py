"""Every job's map in one SQLite database (WAL mode), written by appending what changed.

Three tables:

- ``maps``: one row per job, its metadata (job, class list, next id, frames integrated,
  completeness, the announced frames a complete map lacks: ``missing``, absent in rows written
  before it was kept) as JSON: a few hundred bytes, rewritten at every save;
- ``objects``: one row per map object, its bounded state as :class:`ObjectMap` serialises an
  object (``_object_dict``: voxel keys, counts and depth noise base64-encoded, recent boxes, label and
  existence evidence, provenance), JSON compressed with zlib;
- ``frames``: one row per integrated frame, its seq and camera pose (12 floats as JSON; NULL when
  the frame came without one or the map has let the pose go, keeping only its latest ones).

:meth:`MapStore.save` writes, in one transaction, the metadata row, the rows of the objects the
map reports changed since its last save (:meth:`ObjectMap.changes`: upserted, or deleted when the
object is gone) and the rows of the frames integrated since: its cost follows what changed, not
the size of the map. A map the store has not seen yet (or ``full=True``) is written whole.
:meth:`MapStore.load_all` gives back every map exactly as it was saved; a row that does not
decode (a damaged map row: that map; a damaged object row: that object) is reported and
skipped. :meth:`MapStore.open` sets a database that cannot be read aside
(``<name>.damaged-<time>``) and starts an empty one, so one damaged file never stops a mapper.
"""

from __future__ import annotations

import json
import os
import sqlite3
import threading
import time
import zlib
from pathlib import Path
from typing import NamedTuple

from fusemap.mapping.evidence import MapperSettings
from fusemap.mapping.object_map import ObjectMap, _object_dict, _object_from_dict

SCHEMA = 1


class LoadProblem(NamedTuple):
    """A row that did not load: the job, the object id (None for the map's own row), why."""
    job: str
    object_id: int | None
    error: str


def _encode(obj_dict: dict) -> bytes:
    return zlib.compress(json.dumps(obj_dict).encode(), 1)


def _decode(blob: bytes) -> dict:
    return json.loads(zlib.decompress(blob))


class MapStore:
    """The mapper's maps in one SQLite file. Calls are serialised by a lock of its own."""

    FILE = "maps.sqlite3"

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.RLock()
        self.db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        try:
            version = self.db.execute("PRAGMA user_version").fetchone()[0]
            if version > SCHEMA:
                raise RuntimeError(f"{self.path} was written by a newer FuseMap (schema {version}, this one "
                                   f"reads {SCHEMA}); refusing to touch it")
            self.db.execute("PRAGMA journal_mode=WAL")
            self.db.execute("PRAGMA synchronous=NORMAL")        # WAL: a commit survives a crash of the process
            self.db.executescript(
                "CREATE TABLE IF NOT EXISTS maps (job TEXT PRIMARY KEY, meta TEXT NOT NULL);"
                "CREATE TABLE IF NOT EXISTS objects (job TEXT NOT NULL, id INTEGER NOT NULL, record BLOB NOT NULL,"
                " PRIMARY KEY (job, id)) WITHOUT ROWID;"
                "CREATE TABLE IF NOT EXISTS frames (job TEXT NOT NULL, seq INTEGER NOT NULL, pose TEXT,"
                " PRIMARY KEY (job, seq)) WITHOUT ROWID;"
                f"PRAGMA user_version = {SCHEMA};")
            self.db.execute("SELECT count(*) FROM maps").fetchone()     # the file really is a database
        except BaseException:
            self.db.close()
            raise
        self._seqs: dict[str, set[int]] = {}        # job -> seqs with a frames row
        self._posed: dict[str, set[int]] = {}       # job -> seqs whose row holds a pose

    @classmethod
    def open(cls, path: str | os.PathLike, on_damaged=None) -> "MapStore":
        """The store at ``path``; a file that is not a readable database is renamed aside (with
        its WAL files) and an empty store started, after ``on_damaged(moved_to, error)``."""
        path = Path(path)
        try:
            return cls(path)
        except sqlite3.DatabaseError as e:
            aside = path.with_name(f"{path.name}.damaged-{time.strftime('%Y%m%dT%H%M%S')}")
            for suffix in ("", "-wal", "-shm"):
                p = Path(str(path) + suffix)
                if p.exists():
                    os.replace(p, str(aside) + suffix)
            if on_damaged is not None:
                on_damaged(aside, e)
            return cls(path)

    # -- writing -----------------------------------------------------------------------------
    def save(self, m: ObjectMap, full: bool = False) -> int:
        """Bring the map's rows up to date in one transaction: its metadata, the objects it
        changed since its last save and the frames it integrated since (everything when the
        store has not seen the map, or ``full``). Returns the object rows written or deleted."""
        with self._lock:
            full = full or m.job not in self._seqs
            changed = set(m.objects) if full else m.changes()
            seqs, posed = (set(), set()) if full else (self._seqs[m.job], self._posed[m.job])
            new_seqs = m.seqs - seqs
            let_go = posed - set(m.poses)
            meta = json.dumps({"job": m.job, "class_list": list(m.class_list), "next_id": m.next_id,
                               "frames": m.frames, "complete": m.complete, "missing": m.missing})
            upserts = [(m.job, i, _encode(_object_dict(m.objects[i]))) for i in sorted(changed) if i in m.objects]
            deletes = [(m.job, i) for i in sorted(changed) if i not in m.objects]
            db = self.db
            db.execute("BEGIN")
            try:
                if full:
                    db.execute("DELETE FROM objects WHERE job = ?", (m.job,))
                    db.execute("DELETE FROM frames WHERE job = ?", (m.job,))
                db.execute("INSERT INTO maps VALUES (?, ?) ON CONFLICT (job) DO UPDATE SET meta = excluded.meta",
                           (m.job, meta))
                db.executemany("INSERT INTO objects VALUES (?, ?, ?) ON CONFLICT (job, id) "
                               "DO UPDATE SET record = excluded.record", upserts)
                db.executemany("DELETE FROM objects WHERE job = ? AND id = ?", deletes)
                db.executemany("INSERT OR REPLACE INTO frames VALUES (?, ?, ?)",
                               [(m.job, q, None if q not in m.poses else json.dumps(m.poses[q]))
                                for q in sorted(new_seqs)])
                db.executemany("UPDATE frames SET pose = NULL WHERE job = ? AND seq = ?",
                               [(m.job, q) for q in sorted(let_go)])
                db.execute("COMMIT")
            except BaseException:
                db.execute("ROLLBACK")
                raise
            self._seqs[m.job] = seqs | new_seqs
            self._posed[m.job] = (posed - let_go) | (new_seqs & set(m.poses))
            m.mark_saved(None if full else changed)     # whole: nothing is left to write
            return len(upserts) + len(deletes)

    def delete(self, job: str) -> None:
        """Drop every row of a job."""
        with self._lock:
            self.db.execute("BEGIN")
            try:
                for table in ("objects", "frames", "maps"):
                    self.db.execute(f"DELETE FROM {table} WHERE job = ?", (job,))
                self.db.execute("COMMIT")
            except BaseException:
                self.db.execute("ROLLBACK")
                raise
            self._seqs.pop(job, None)
            self._posed.pop(job, None)

    # -- reading -----------------------------------------------------------------------------
    def jobs(self) -> list[str]:
        with self._lock:
            return [r[0] for r in self.db.execute("SELECT job FROM maps ORDER BY job")]

    def load_all(self, settings: MapperSettings | None = None) -> tuple[dict[str, ObjectMap], list[LoadProblem]]:
        """Every map, as it was last saved, and the rows that did not load (skipped)."""
        maps: dict[str, ObjectMap] = {}
        problems: list[LoadProblem] = []
        with self._lock:
            for job, meta in self.db.execute("SELECT job, meta FROM maps ORDER BY job").fetchall():
                try:
                    m = self._load_map(job, meta, settings, problems)
                except Exception as e:                  # its own row is damaged: the map is skipped
                    problems.append(LoadProblem(job, None, f"{type(e).__name__}: {e}"))
                    continue
                maps[job] = m
        return maps, problems

    def load(self, job: str, settings: MapperSettings | None = None) -> tuple[ObjectMap | None, list[LoadProblem]]:
        """One job's map as it was last saved (None when the store has none, or its row is
        damaged: then a problem says so), and the rows that did not load."""
        problems: list[LoadProblem] = []
        with self._lock:
            row = self.db.execute("SELECT meta FROM maps WHERE job = ?", (job,)).fetchone()
            if row is None:
                return None, problems
            try:
                return self._load_map(job, row[0], settings, problems), problems
            except Exception as e:                      # its own row is damaged
                problems.append(LoadProblem(job, None, f"{type(e).__name__}: {e}"))
                return None, problems

    def _load_map(self, job: str, meta: str, settings, problems: list) -> ObjectMap:
        d = json.loads(meta)
        if d.get("job") != job:
            raise ValueError(f"the row names job {d.get('job')!r}")
        frames = self.db.execute("SELECT seq, pose FROM frames WHERE job = ? ORDER BY seq", (job,)).fetchall()
        poses = {str(q): json.loads(p) for q, p in frames if p is not None}
        m = ObjectMap.from_dict({**d, "seqs": [q for q, _ in frames], "poses": poses, "objects": []}, settings)
        for i, blob in self.db.execute("SELECT id, record FROM objects WHERE job = ? ORDER BY id", (job,)):
            try:
                obj = _object_from_dict(_decode(blob), m.settings, m.geometry)
                if obj.id != i:
                    raise ValueError(f"the record is of object {obj.id}")
            except Exception as e:                      # a damaged object row: that object is skipped
                problems.append(LoadProblem(job, int(i), f"{type(e).__name__}: {e}"))
                continue
            m.objects[obj.id] = obj
        self._seqs[job] = set(m.seqs)
        self._posed[job] = set(m.poses)
        m.mark_saved()
        return m

    def size_bytes(self) -> int:
        """The database's size on disk, its WAL included."""
        return sum(Path(str(self.path) + s).stat().st_size for s in ("", "-wal") if Path(str(self.path) + s).exists())

    def close(self) -> None:
        with self._lock:
            self.db.close()
