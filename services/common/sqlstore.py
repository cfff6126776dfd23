"""A versioned SQLite store: the one way a service keeps state that survives a restart.

Each service owns its tables and declares them as a :class:`Schema`, a list of numbered migrations;
:func:`open_store` opens (or creates) the file and applies the pending migrations in order, each in its own
transaction that also records the new version in ``arcoord_schema``, so a crash mid-migration leaves the file
at the previous version. A file written by a newer arcoord (a higher recorded version), a file of another
schema and an SQLite file that is not an arcoord store are refused. SQLite ignores ``PRAGMA foreign_keys``
inside a transaction, so a migration cannot switch foreign keys off.

Durability: a file store runs in WAL mode with ``synchronous=NORMAL``: a committed transaction survives the
process being killed; a power cut may lose the last few commits, never consistency.

Threads: a :class:`Store` holds one connection (``check_same_thread=False``) behind a re-entrant lock, shared
by every thread of the service (Zenoh callback threads, a worker). ``transaction()`` and ``read()`` hold the
lock for their whole block, so blocks run one at a time: keep them short, and fetch rows inside the block
(a cursor must not leave it). Another process on the same file waits for a writer through SQLite's own locks
(``BEGIN IMMEDIATE``, a busy timeout of 5 s); ``read()`` sees one snapshot.

Encryption at rest: with a key, the file (and its WAL) is encrypted by SQLCipher through ``sqlcipher3``; the
block of a ``transaction()`` or ``read()`` still sees the standard library's ``sqlite3`` exception classes.
The key (``ARCOORD_STORE_KEY``, at least 32 characters) is a machine secret like ``openssl rand -hex 32``, not
a password a person picks, so SQLCipher's raw 256-bit key is derived from it with a fast KDF, HKDF-SHA256
(RFC 5869)::

    raw_key = HKDF-SHA256(ikm=key as UTF-8, salt=b"arcoord.sqlstore", info=b"sqlcipher raw key v1", length=32)

and handed over as ``PRAGMA key = "x'<raw_key hex>'"``. SQLCipher's own passphrase KDF (PBKDF2-SHA512, 256,000
iterations) would cost every open about 0.2 s (HKDF: microseconds) and adds nothing to a secret of 32 random
characters. To open a file by hand: ``sqlcipher FILE`` then ``PRAGMA key = "x'<sqlcipher_raw_key(key).hex()>'"``.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import sqlite3
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Callable, Iterator, NoReturn

from arcoord.common.errors import StoreError

log = logging.getLogger(__name__)

SCHEMA_TABLE = "arcoord_schema"
MIN_KEY_CHARS = 32
KEY_ENV = "ARCOORD_STORE_KEY"
BUSY_TIMEOUT_S = 5.0  # another process's write transaction waited for before SQLITE_BUSY
WAL_SIZE_LIMIT_BYTES = 64 << 20  # the WAL shrinks back to this after a checkpoint: a big batch leaves no huge file
# Part of every encrypted file's key: changing either makes every existing encrypted store unreadable.
KDF_SALT = b"arcoord.sqlstore"
KDF_INFO = b"sqlcipher raw key v1"

_PLAIN_HEADER = b"SQLite format 3\x00"


@dataclass(frozen=True)
class Migration:
    """Schema version ``version``: its SQL ``statements`` (one statement each) run in order, then ``apply``.

    ``apply`` is Python for a data migration; it gets the connection inside the migration's transaction and
    must neither commit nor roll back.
    """

    version: int
    statements: tuple[str, ...] = ()
    apply: Callable[[sqlite3.Connection], None] | None = None

    def __post_init__(self) -> None:
        if isinstance(self.version, bool) or not isinstance(self.version, int) or self.version < 1:
            raise StoreError(f"a migration's version must be a whole number >= 1, not {self.version!r}")
        if isinstance(self.statements, (str, bytes)):  # a lone string would run as one statement per character
            raise StoreError(f"migration {self.version}: statements must be a tuple of SQL strings, not one string")
        statements = tuple(self.statements)
        if not all(isinstance(s, str) and s.strip() for s in statements):
            raise StoreError(f"migration {self.version}: every statement must be non-empty SQL text")
        if not statements and self.apply is None:
            raise StoreError(f"migration {self.version} has neither statements nor apply")
        object.__setattr__(self, "statements", statements)


@dataclass(frozen=True)
class Schema:
    """The tables of one service (``name``, e.g. ``"globalmap"``): migrations numbered 1..N in order."""

    name: str
    migrations: tuple[Migration, ...]

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.strip():
            raise StoreError(f"a schema needs a name, not {self.name!r}")
        migrations = tuple(self.migrations)
        versions = [m.version for m in migrations]
        if not migrations or versions != list(range(1, len(migrations) + 1)):
            raise StoreError(f"schema {self.name!r}: migration versions must be 1..N (N >= 1) in order, got {versions}")
        object.__setattr__(self, "migrations", migrations)

    @property
    def version(self) -> int:
        return self.migrations[-1].version


def _hkdf_sha256(ikm: bytes, salt: bytes, info: bytes) -> bytes:
    """The first 32 bytes of HKDF-SHA256 (RFC 5869): extract, then the first block of expand."""
    prk = hmac.new(salt, ikm, hashlib.sha256).digest()
    return hmac.new(prk, info + b"\x01", hashlib.sha256).digest()


def sqlcipher_raw_key(key: str) -> bytes:
    """SQLCipher's 32-byte raw key for ``key`` (``StoreError`` if it is shorter than 32 characters)."""
    if not isinstance(key, str) or len(key) < MIN_KEY_CHARS:
        length = len(key) if isinstance(key, str) else type(key).__name__
        raise StoreError(
            f"{KEY_ENV} must be at least {MIN_KEY_CHARS} characters (e.g. openssl rand -hex 32), not {length}"
        )
    return _hkdf_sha256(key.encode("utf-8"), KDF_SALT, KDF_INFO)


def _driver(key: str | None) -> ModuleType:
    if key is None:
        return sqlite3
    try:
        import sqlcipher3
    except ImportError as e:  # only an encrypted store needs it
        raise StoreError(f"{KEY_ENV} is set but sqlcipher3 is not installed (pip install sqlcipher3-binary)") from e
    return sqlcipher3


def _has_plain_header(path: Path) -> bool:
    try:
        with path.open("rb") as f:
            return f.read(len(_PLAIN_HEADER)) == _PLAIN_HEADER
    except OSError:
        return False


def _unreadable(where: str, path: Path | None, key: str | None, error: Exception) -> StoreError:
    """The error a person can act on for a file that fails its first read."""
    plain = path is not None and _has_plain_header(path)
    if key is None and not plain:
        return StoreError(f"{where} is encrypted (or is not an SQLite file): set {KEY_ENV}")
    if key is not None and plain:
        return StoreError(f"{where} is not encrypted: open it without {KEY_ENV} (or encrypt a copy, sqlcipher_export)")
    if key is not None:
        return StoreError(f"{where} cannot be read with this {KEY_ENV}: set the key it was written with")
    return StoreError(f"{where} cannot be read: {error}")


def _connect(path: Path | None, key: str | None) -> tuple[sqlite3.Connection, ModuleType]:
    where = str(path) if path is not None else "the in-memory store"
    driver = _driver(key)
    raw_key = sqlcipher_raw_key(key) if key is not None else None
    if path is not None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise StoreError(f"cannot create the folder of {where}: {e}") from e
    try:
        # isolation_level=None: the driver opens no transaction of its own; transaction() says BEGIN and COMMIT.
        conn = driver.connect(
            str(path) if path is not None else ":memory:",
            timeout=BUSY_TIMEOUT_S,
            isolation_level=None,
            check_same_thread=False,
        )
    except driver.Error as e:
        raise StoreError(f"cannot open {where}: {e}") from e
    try:
        if raw_key is not None:
            # StoreError says what is wrong; SQLCipher would also print its HMAC failures on every wrong key.
            conn.execute("PRAGMA cipher_log_level = NONE")
            conn.execute(f"PRAGMA key = \"x'{raw_key.hex()}'\"")
        try:
            conn.execute("SELECT count(*) FROM sqlite_master").fetchone()  # the first read decrypts page 1
        except driver.DatabaseError as e:
            raise _unreadable(where, path, key, e) from e
        if path is not None:
            conn.execute("PRAGMA journal_mode = WAL")
            conn.execute("PRAGMA synchronous = NORMAL")
            conn.execute(f"PRAGMA journal_size_limit = {WAL_SIZE_LIMIT_BYTES}")
        conn.execute("PRAGMA foreign_keys = ON")
    except driver.Error as e:
        conn.close()
        raise StoreError(f"cannot open {where}: {e}") from e
    except BaseException:
        conn.close()
        raise
    return conn, driver


def open_store(path: str | Path | None, schema: Schema, key: str | None = None) -> Store:
    """The store of ``schema`` at ``path`` (``None``: in memory), migrated to ``schema.version``.

    ``key`` (``None`` or empty: not encrypted) encrypts the file with SQLCipher. ``StoreError`` for a key shorter
    than 32 characters, a file that this key (or no key) cannot read, a file of another schema or of a newer
    version, and a migration that fails (the file then stays at the version before it).
    """
    path = Path(path) if path is not None else None
    conn, driver = _connect(path, key or None)
    try:
        return Store(conn, driver, path, schema)
    except BaseException:
        conn.close()
        raise


def _as_sqlite3_error(error: Exception) -> sqlite3.Error:
    """``error`` of the sqlcipher3 driver as the sqlite3 class of the same name, so callers catch one family."""
    translated = getattr(sqlite3, type(error).__name__, sqlite3.DatabaseError)(*error.args)
    for attribute in ("sqlite_errorcode", "sqlite_errorname"):
        if hasattr(error, attribute):
            setattr(translated, attribute, getattr(error, attribute))
    return translated


class Store:
    """An open SQLite store; a context manager that closes it on exit. Built by :func:`open_store`."""

    def __init__(self, conn: sqlite3.Connection, driver: ModuleType, path: Path | None, schema: Schema):
        self.path = path
        self.schema = schema
        self._conn: sqlite3.Connection | None = conn
        self._driver = driver
        self._lock = threading.RLock()
        self._where = str(path) if path is not None else "the in-memory store"
        self.version = self._migrate()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None

    def _live(self) -> sqlite3.Connection:
        if self._conn is None:
            raise StoreError(f"{self._where} is closed")
        return self._conn

    def _raise_from(self, error: BaseException) -> NoReturn:
        if self._driver is not sqlite3 and isinstance(error, self._driver.Error):
            raise _as_sqlite3_error(error) from error
        raise error

    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """A write transaction: ``BEGIN IMMEDIATE``, then ``COMMIT``, or ``ROLLBACK`` if the block raises."""
        with self._lock:
            conn = self._live()
            if conn.in_transaction:
                raise StoreError(f"{self._where}: a transaction() cannot be nested in a transaction() or read()")
            try:
                conn.execute("BEGIN IMMEDIATE")  # the write lock up front: no SQLITE_BUSY halfway through
                yield conn
                conn.execute("COMMIT")
            except BaseException as e:
                if conn.in_transaction:
                    conn.execute("ROLLBACK")
                self._raise_from(e)

    @contextmanager
    def read(self) -> Iterator[sqlite3.Connection]:
        """Queries on one snapshot; a write in the block raises. Inside a transaction(), that transaction's view."""
        with self._lock:
            conn = self._live()
            if conn.in_transaction:
                try:
                    yield conn
                except BaseException as e:
                    self._raise_from(e)
                return
            conn.execute("PRAGMA query_only = ON")
            try:
                conn.execute("BEGIN")
                yield conn
            except BaseException as e:
                self._raise_from(e)
            finally:
                if conn.in_transaction:
                    conn.execute("ROLLBACK")
                conn.execute("PRAGMA query_only = OFF")

    def _recorded_version(self, conn: sqlite3.Connection) -> int:
        """The file's schema version (0: a new file), refusing what this schema cannot open."""
        tables = [row[0] for row in conn.execute(
            "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite\\_%' ESCAPE '\\'"
        )]
        if SCHEMA_TABLE not in tables:
            if tables:
                raise StoreError(
                    f"{self._where} holds tables ({', '.join(sorted(tables)[:5])}) but no {SCHEMA_TABLE}: "
                    "it is not an arcoord store"
                )
            conn.execute(
                f"CREATE TABLE {SCHEMA_TABLE} (name TEXT PRIMARY KEY, version INTEGER NOT NULL, "
                "updated_unix_ms INTEGER NOT NULL)"
            )
            return 0
        recorded = dict(conn.execute(f"SELECT name, version FROM {SCHEMA_TABLE}").fetchall())
        others = sorted(set(recorded) - {self.schema.name})
        if others:
            raise StoreError(f"{self._where} holds schema {others[0]!r}, not {self.schema.name!r}")
        version = recorded.get(self.schema.name, 0)
        if version > self.schema.version:
            raise StoreError(
                f"{self._where} holds schema {self.schema.name!r} at version {version}, but this arcoord knows "
                f"versions up to {self.schema.version}: it was written by a newer arcoord"
            )
        return version

    def _migrate(self) -> int:
        """Apply the pending migrations, each in its own transaction; the version the file is at."""
        while True:
            with self.transaction() as conn:
                current = self._recorded_version(conn)  # read again each time: another process may migrate too
                if current == self.schema.version:
                    return current
                migration = self.schema.migrations[current]
                try:
                    for statement in migration.statements:
                        conn.execute(statement)
                    if migration.apply is not None:
                        migration.apply(conn)
                except Exception as e:
                    raise StoreError(
                        f"{self._where}: migration {migration.version} of schema {self.schema.name!r} failed "
                        f"({type(e).__name__}: {e}); the file stays at version {current}"
                    ) from e
                if not conn.in_transaction:
                    raise StoreError(
                        f"{self._where}: migration {migration.version} of schema {self.schema.name!r} ended its "
                        "transaction itself (COMMIT or ROLLBACK); a migration must leave that to the store"
                    )
                conn.execute(
                    f"INSERT INTO {SCHEMA_TABLE} (name, version, updated_unix_ms) VALUES (?, ?, ?) "
                    "ON CONFLICT (name) DO UPDATE SET version = excluded.version, "
                    "updated_unix_ms = excluded.updated_unix_ms",
                    (self.schema.name, migration.version, time.time_ns() // 1_000_000),
                )
            log.info("%s: schema %r migrated to version %d", self._where, self.schema.name, migration.version)
