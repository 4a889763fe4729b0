"""The jobs on disk: one JSON row each (:func:`fusemap.jobs.model.job_record`) in
``<folder>/jobs.sqlite3``, and the deletions the mapper has not confirmed yet. A write that
cannot be made (SQLite's lock held elsewhere for ``busy_timeout`` seconds, a full disk, a
read-only file) raises :class:`~fusemap.jobs.errors.StoreUnavailable` and changes nothing: each
write is one transaction."""

from __future__ import annotations

import json
import logging
import sqlite3
import threading
import time
from pathlib import Path

from fusemap.jobs.errors import StoreUnavailable
from fusemap.runtime.logs import log_event

log = logging.getLogger("fusemap.jobs.store")


class JobStore:
    """The jobs, one JSON row each, in ``<folder>/jobs.sqlite3``; and the deletions the mapper
    has not confirmed yet. Safe to use from several threads."""

    FILE = "jobs.sqlite3"
    SCHEMA = 1

    def __init__(self, folder: str | Path, busy_timeout: float = 10.0):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.path = self.folder / self.FILE
        self.lock = threading.Lock()
        self.db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None, timeout=busy_timeout)
        with self.lock:
            version = self.db.execute("PRAGMA user_version").fetchone()[0]
            if version > self.SCHEMA:
                raise RuntimeError(f"{self.path} was written by a newer FuseMap (schema {version})")
            self.db.execute("PRAGMA journal_mode=WAL")
            self.db.execute("CREATE TABLE IF NOT EXISTS jobs (id TEXT PRIMARY KEY, created REAL NOT NULL, "
                            "record TEXT NOT NULL)")
            self.db.execute("CREATE TABLE IF NOT EXISTS deleted (id TEXT PRIMARY KEY, at REAL NOT NULL, mappers TEXT)")
            columns = {r[1] for r in self.db.execute("PRAGMA table_info(deleted)")}
            if "mappers" not in columns:            # a store from before jobs were partitioned
                self.db.execute("ALTER TABLE deleted ADD COLUMN mappers TEXT")
            self.db.execute(f"PRAGMA user_version = {self.SCHEMA}")

    def _write(self, *statements: tuple[str, tuple]) -> None:
        """The statements in one transaction: all of them, or (StoreUnavailable) none."""
        with self.lock:
            try:
                self.db.execute("BEGIN IMMEDIATE")
                try:
                    for sql, args in statements:
                        self.db.execute(sql, args)
                    self.db.execute("COMMIT")
                except BaseException:
                    self.db.execute("ROLLBACK")
                    raise
            except (sqlite3.Error, OSError) as e:
                raise StoreUnavailable(f"{self.path.name}: {e}") from None

    def put(self, record: dict) -> None:
        self._write(("INSERT OR REPLACE INTO jobs (id, created, record) VALUES (?, ?, ?)",
                     (record["id"], record["created"], json.dumps(record))))

    def forget(self, job_id: str) -> None:
        """Remove a job that never was one (its request was refused after it was written)."""
        self._write(("DELETE FROM jobs WHERE id = ?", (job_id,)))

    def load(self) -> list[dict]:
        """Every job's record, oldest first; a damaged row is logged and skipped."""
        with self.lock:
            rows = self.db.execute("SELECT id, record FROM jobs ORDER BY created").fetchall()
        out = []
        for job_id, text in rows:
            try:
                record = json.loads(text)
                if not isinstance(record, dict):
                    raise ValueError("not a JSON object")
                out.append(record)
            except ValueError as e:
                log_event(log, logging.ERROR, "could not load job", job=job_id, error=str(e))
        return out

    def delete(self, job_id: str, mappers: list[str]) -> None:
        """Forget a job; its deletion waits in the table until each of ``mappers`` (the mapper
        instances that may hold its map) confirms it."""
        self._write(("DELETE FROM jobs WHERE id = ?", (job_id,)),
                    ("INSERT OR REPLACE INTO deleted (id, at, mappers) VALUES (?, ?, ?)",
                     (job_id, time.time(), json.dumps(sorted(set(mappers))))))

    def pending_deletions(self) -> list[tuple[str, list[str] | None]]:
        """The deletions not confirmed yet: (job, the mapper instances still to confirm; None for a
        deletion from before jobs were partitioned, which any mapper confirms), oldest first."""
        with self.lock:
            rows = self.db.execute("SELECT id, mappers FROM deleted ORDER BY at").fetchall()
        return [(job_id, None if mappers is None else list(json.loads(mappers))) for job_id, mappers in rows]

    def deletion_done(self, job_id: str, remaining: list[str] | None = None) -> None:
        """Confirmations came: ``remaining`` mapper instances have still to confirm (none: the
        deletion is done)."""
        if remaining:
            self._write(("UPDATE deleted SET mappers = ? WHERE id = ?", (json.dumps(sorted(remaining)), job_id)))
        else:
            self._write(("DELETE FROM deleted WHERE id = ?", (job_id,)))

    def close(self) -> None:
        with self.lock:
            self.db.close()
