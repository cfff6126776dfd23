"""The spaces the orchestrator serves, their quotas and their application keys, kept in its SQLite store
(``<data_dir>/orchestrator.sqlite``) so that a restarted orchestrator on the same data_dir serves them again."""

from __future__ import annotations

import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path

from arcoord.common.errors import StoreError
from arcoord.common.sqlstore import Migration, Schema, open_store
from arcoord.orchestrator.appkeys import AppKey
from arcoord.orchestrator.backends.base import SpaceSpec

STORE_FILE = "orchestrator.sqlite"

SCHEMA = Schema(
    "orchestrator",
    migrations=(
        Migration(
            1,
            statements=(
                """CREATE TABLE spaces (
                    space TEXT PRIMARY KEY,
                    max_devices INTEGER NOT NULL CHECK (max_devices >= 1),
                    max_anchors INTEGER NOT NULL CHECK (max_anchors >= 1),
                    anchor_ttl_s REAL NOT NULL CHECK (anchor_ttl_s > 0),
                    created_unix_ms INTEGER NOT NULL
                )""",
            ),
        ),
        Migration(
            2,
            statements=(
                """CREATE TABLE app_keys (
                    key_id TEXT PRIMARY KEY,
                    space TEXT NOT NULL REFERENCES spaces (space) ON DELETE CASCADE,
                    name TEXT NOT NULL,
                    secret_sha256 BLOB NOT NULL,
                    created_unix_ms INTEGER NOT NULL
                )""",
            ),
        ),
    ),
)


@dataclass(frozen=True)
class Space:
    """A space and its quotas: the devices it admits, the live anchors its global map holds and their lifetime."""

    space: str
    max_devices: int
    max_anchors: int
    anchor_ttl_s: float
    created_at: float  # Unix seconds, to the millisecond (as stored)

    @classmethod
    def new(cls, space: str, max_devices: int, max_anchors: int, anchor_ttl_s: float) -> Space:
        return cls(space, max_devices, max_anchors, anchor_ttl_s, round(time.time() * 1000) / 1000)

    @property
    def spec(self) -> SpaceSpec:
        return SpaceSpec(self.space, self.max_anchors, self.anchor_ttl_s, self.max_devices)


class SpaceRecords:
    """The spaces' rows of the orchestrator's store (``path`` None: in memory, forgotten when it ends)."""

    def __init__(self, path: Path | None, key: str = ""):
        self.path = path
        self._store = open_store(path, SCHEMA, key or None)

    def load(self) -> list[Space]:
        with self._store.read() as conn:
            rows = conn.execute(
                "SELECT space, max_devices, max_anchors, anchor_ttl_s, created_unix_ms FROM spaces ORDER BY space"
            ).fetchall()
        return [Space(space, devices, anchors, ttl_s, created_ms / 1000.0) for space, devices, anchors, ttl_s,
                created_ms in rows]  # fmt: skip

    def add(self, space: Space) -> None:
        try:
            with self._store.transaction() as conn:
                conn.execute(
                    "INSERT INTO spaces (space, max_devices, max_anchors, anchor_ttl_s, created_unix_ms) "
                    "VALUES (?, ?, ?, ?, ?)",
                    (space.space, space.max_devices, space.max_anchors, space.anchor_ttl_s,
                     round(space.created_at * 1000)),
                )  # fmt: skip
        except sqlite3.Error as exc:
            raise StoreError(f"{self._where}: cannot record space {space.space}: {exc}") from None

    def remove(self, space: str) -> None:
        try:
            with self._store.transaction() as conn:
                conn.execute("DELETE FROM spaces WHERE space = ?", (space,))
        except sqlite3.Error as exc:
            raise StoreError(f"{self._where}: cannot forget space {space}: {exc}") from None

    def app_keys(self) -> list[AppKey]:
        with self._store.read() as conn:
            rows = conn.execute(
                "SELECT key_id, space, name, secret_sha256, created_unix_ms FROM app_keys ORDER BY created_unix_ms"
            ).fetchall()
        return [AppKey(key_id, space, name, bytes(sha), ms / 1000.0) for key_id, space, name, sha, ms in rows]

    def add_app_key(self, key: AppKey) -> None:
        try:
            with self._store.transaction() as conn:
                conn.execute(
                    "INSERT INTO app_keys (key_id, space, name, secret_sha256, created_unix_ms) VALUES (?, ?, ?, ?, ?)",
                    (key.key_id, key.space, key.name, key.secret_sha256, round(key.created_at * 1000)),
                )
        except sqlite3.Error as exc:
            raise StoreError(f"{self._where}: cannot record an application key of {key.space}: {exc}") from None

    def remove_app_keys(self, space: str, key_id: str | None = None) -> None:
        """Forget one key of ``space`` (``key_id``), or all of them."""
        try:
            with self._store.transaction() as conn:
                if key_id is None:
                    conn.execute("DELETE FROM app_keys WHERE space = ?", (space,))
                else:
                    conn.execute("DELETE FROM app_keys WHERE space = ? AND key_id = ?", (space, key_id))
        except sqlite3.Error as exc:
            raise StoreError(f"{self._where}: cannot forget application keys of {space}: {exc}") from None

    def close(self) -> None:
        self._store.close()

    @property
    def _where(self) -> str:
        return str(self.path) if self.path is not None else "the in-memory store"
