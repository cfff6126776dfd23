"""What the local backend runs, kept in ``<data_dir>/local-backend.sqlite`` (the project's versioned SQLite store,
encrypted with the store key when one is set): per device and per space, its spec and, per service, the process
(pid and start time), ports, generation and environment, so that the orchestrator that follows a crashed one takes
the processes over (``AdoptedProcess``) or starts again the ones that ended meanwhile. The warm pool's idle processes
are recorded too (kind ``pool``), for that orchestrator to stop them: they serve nobody yet."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

from arcoord.common.errors import StoreError
from arcoord.common.sqlstore import Migration, Schema, open_store

STORE_FILE = "local-backend.sqlite"

SCHEMA = Schema(
    "local-backend",
    migrations=(
        Migration(
            1,
            statements=(
                """CREATE TABLE groups (
                    key TEXT PRIMARY KEY,
                    kind TEXT NOT NULL CHECK (kind IN ('device', 'space')),
                    record TEXT NOT NULL
                )""",
            ),
        ),
        Migration(
            2,
            statements=(
                """CREATE TABLE groups_v2 (
                    key TEXT PRIMARY KEY,
                    kind TEXT NOT NULL CHECK (kind IN ('device', 'space', 'pool')),
                    record TEXT NOT NULL
                )""",
                "INSERT INTO groups_v2 (key, kind, record) SELECT key, kind, record FROM groups",
                "DROP TABLE groups",
                "ALTER TABLE groups_v2 RENAME TO groups",
            ),
        ),
    ),
)


class LocalRecords:
    def __init__(self, path: Path, key: str = ""):
        self.path = path
        self._store = open_store(path, SCHEMA, key or None)

    def load(self) -> list[tuple[str, dict]]:
        """(kind, record) of every group, devices first (their spaces' maps are adopted after them either way)."""
        with self._store.read() as conn:
            rows = conn.execute("SELECT kind, record FROM groups ORDER BY kind, key").fetchall()
        return [(kind, json.loads(record)) for kind, record in rows]

    def put(self, key: str, kind: str, record: dict) -> None:
        try:
            with self._store.transaction() as conn:
                conn.execute("INSERT OR REPLACE INTO groups (key, kind, record) VALUES (?, ?, ?)",
                             (key, kind, json.dumps(record)))  # fmt: skip
        except sqlite3.Error as exc:
            raise StoreError(f"{self.path}: cannot record {key}: {exc}") from None

    def remove(self, key: str) -> None:
        try:
            with self._store.transaction() as conn:
                conn.execute("DELETE FROM groups WHERE key = ?", (key,))
        except sqlite3.Error as exc:
            raise StoreError(f"{self.path}: cannot forget {key}: {exc}") from None

    def close(self) -> None:
        self._store.close()
