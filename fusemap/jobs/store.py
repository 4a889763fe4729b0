"""The jobs on disk: one JSON row each (:func:`fusemap.jobs.model.job_record`) in
``<folder>/jobs.sqlite3``, and the deletions the mapper has not confirmed yet."""

from __future__ import annotations

import json
import logging
import sqlite3
import threading
import time
from pathlib import Path

from fusemap.runtime.logs import log_event

log = logging.getLogger("fusemap.jobs.store")


class JobStore:
    """The jobs, one JSON row each, in ``<folder>/jobs.sqlite3``; and the deletions the mapper
    has not confirmed yet. Safe to use from several threads."""

    FILE = "jobs.sqlite3"
    SCHEMA = 1

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.path = self.folder / self.FILE
        self.lock = threading.Lock()
        self.db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None, timeout=10)
        with self.lock:
            version = self.db.execute("PRAGMA user_version").fetchone()[0]
            if version > self.SCHEMA:
                raise RuntimeError(f"{self.path} was written by a newer FuseMap (schema {version})")
            self.db.execute("PRAGMA journal_mode=WAL")
            self.db.execute("CREATE TABLE IF NOT EXISTS jobs (id TEXT PRIMARY KEY, created REAL NOT NULL, "
                            "record TEXT NOT NULL)")
            self.db.execute("CREATE TABLE IF NOT EXISTS deleted (id TEXT PRIMARY KEY, at REAL NOT NULL)")
            self.db.execute(f"PRAGMA user_version = {self.SCHEMA}")

    def put(self, record: dict) -> None:
        text = json.dumps(record)
        with self.lock:
            self.db.execute("INSERT OR REPLACE INTO jobs (id, created, record) VALUES (?, ?, ?)",
                            (record["id"], record["created"], text))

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

    def delete(self, job_id: str) -> None:
        """Forget a job; its deletion waits in the table until the mapper confirms it."""
        with self.lock:
            self.db.execute("DELETE FROM jobs WHERE id = ?", (job_id,))
            self.db.execute("INSERT OR REPLACE INTO deleted (id, at) VALUES (?, ?)", (job_id, time.time()))

    def pending_deletions(self) -> list[str]:
        with self.lock:
            return [r[0] for r in self.db.execute("SELECT id FROM deleted ORDER BY at").fetchall()]

    def deletion_done(self, job_id: str) -> None:
        with self.lock:
            self.db.execute("DELETE FROM deleted WHERE id = ?", (job_id,))

    def close(self) -> None:
        with self.lock:
            self.db.close()
