"""The versioned SQLite store on real files: migrations, transactions, a killed writer, encryption, threads."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from arcoord.common.errors import ArcoordError, StoreError
from arcoord.common.sqlstore import (
    KDF_INFO,
    KDF_SALT,
    Migration,
    Schema,
    _hkdf_sha256,
    open_store,
    sqlcipher_raw_key,
)

KEY = "3f9c2a7be41d08c6f5a93e27d1b04c8e9a6f2d3c7b1e0a48"  # 48 characters, as from openssl rand -hex 24
OTHER_KEY = "a" * 32
MARKER = b"ARCOORD-PLAINTEXT-MARKER:landmark-descriptor-0xC0FFEE"

# Each migration appends its name to `applied`, so a test sees which ran, in which order, how often.
LOG_MIGRATIONS = (
    Migration(1, ("CREATE TABLE applied (seq INTEGER PRIMARY KEY, name TEXT NOT NULL)",
                  "INSERT INTO applied (name) VALUES ('m1')")),
    Migration(2, ("CREATE TABLE keyframes (id INTEGER PRIMARY KEY, descriptor BLOB NOT NULL)",
                  "INSERT INTO applied (name) VALUES ('m2')")),
    Migration(3, ("ALTER TABLE keyframes ADD COLUMN stamp_ns INTEGER",
                  "INSERT INTO applied (name) VALUES ('m3')")),
)
ITEMS = Schema("items", (Migration(1, ("CREATE TABLE items (id INTEGER PRIMARY KEY, tag TEXT, data BLOB)",)),))


def log_schema(version: int, name: str = "globalmap") -> Schema:
    return Schema(name, LOG_MIGRATIONS[:version])


def applied(store) -> list[str]:
    with store.read() as conn:
        return [name for (name,) in conn.execute("SELECT name FROM applied ORDER BY seq")]


def recorded(path: Path) -> list[tuple]:
    """The bookkeeping row of a plain file, read with the standard library alone."""
    conn = sqlite3.connect(path)
    try:
        return conn.execute("SELECT name, version, updated_unix_ms FROM arcoord_schema").fetchall()
    finally:
        conn.close()


def count_items(store) -> int:
    with store.read() as conn:
        return conn.execute("SELECT count(*) FROM items").fetchone()[0]


# ----------------------------------------------------------------------------------------------
# Schemas and migrations


def test_migrations_run_in_order_once_and_a_reopen_applies_only_the_new_ones(tmp_path):
    path = tmp_path / "state" / "globalmap.db"  # the parent folder does not exist yet
    before_ms = time.time_ns() // 1_000_000
    with open_store(path, log_schema(2)) as store:
        assert store.version == 2 and store.path == path
        assert applied(store) == ["m1", "m2"]
    with open_store(path, log_schema(2)) as store:
        assert applied(store) == ["m1", "m2"]
    with open_store(path, log_schema(3)) as store:
        assert store.version == 3 and applied(store) == ["m1", "m2", "m3"]
        with store.read() as conn:
            assert "stamp_ns" in [row[1] for row in conn.execute("PRAGMA table_info(keyframes)")]
    [(name, version, updated_unix_ms)] = recorded(path)
    assert (name, version) == ("globalmap", 3) and before_ms <= updated_unix_ms <= time.time_ns() // 1_000_000


def test_a_data_migration_rewrites_rows_in_python(tmp_path):
    def split_names(conn: sqlite3.Connection) -> None:
        rows = conn.execute("SELECT id, full_name FROM people").fetchall()
        conn.executemany("UPDATE people SET first = ?, last = ? WHERE id = ?",
                         [(*full.split(" ", 1), pid) for pid, full in rows])

    v1 = Migration(1, ("CREATE TABLE people (id INTEGER PRIMARY KEY, full_name TEXT NOT NULL)",))
    v2 = Migration(2, ("ALTER TABLE people ADD COLUMN first TEXT", "ALTER TABLE people ADD COLUMN last TEXT"),
                   apply=split_names)
    path = tmp_path / "people.db"
    with open_store(path, Schema("people", (v1,))) as store, store.transaction() as conn:
        conn.executemany("INSERT INTO people (full_name) VALUES (?)", [("Ada Lovelace",), ("Alan Turing",)])
    with open_store(path, Schema("people", (v1, v2))) as store, store.read() as conn:
        assert conn.execute("SELECT first, last FROM people ORDER BY id").fetchall() == [
            ("Ada", "Lovelace"), ("Alan", "Turing")]


def test_a_file_written_by_a_newer_arcoord_is_refused_with_both_versions(tmp_path):
    path = tmp_path / "globalmap.db"
    open_store(path, log_schema(3)).close()
    with pytest.raises(StoreError, match=r"at version 3, but this arcoord knows versions up to 2.*newer arcoord"):
        open_store(path, log_schema(2))
    assert recorded(path)[0][:2] == ("globalmap", 3)


def test_a_file_of_another_schema_is_refused(tmp_path):
    path = tmp_path / "store.db"
    open_store(path, log_schema(1, name="orchestrator")).close()
    with pytest.raises(StoreError, match="holds schema 'orchestrator', not 'globalmap'"):
        open_store(path, log_schema(1, name="globalmap"))


def test_an_sqlite_file_that_is_no_arcoord_store_is_refused(tmp_path):
    path = tmp_path / "foreign.db"
    conn = sqlite3.connect(path)
    conn.execute("CREATE TABLE somebody_elses (x)")
    conn.commit()
    conn.close()
    with pytest.raises(StoreError, match=r"holds tables \(somebody_elses\) but no arcoord_schema"):
        open_store(path, ITEMS)


@pytest.mark.parametrize("versions", [(1, 3), (2,), (1, 1), (2, 1), ()])
def test_migration_versions_must_be_consecutive_from_one(versions):
    with pytest.raises(StoreError, match=r"must be 1\.\.N \(N >= 1\) in order"):
        Schema("bad", tuple(Migration(v, ("SELECT 1",)) for v in versions))


def test_malformed_migrations_are_refused_when_built():
    with pytest.raises(StoreError, match="not one string"):
        Migration(1, "CREATE TABLE t (x)")
    with pytest.raises(StoreError, match="neither statements nor apply"):
        Migration(1)
    with pytest.raises(StoreError, match=">= 1"):
        Migration(0, ("SELECT 1",))
    assert issubclass(StoreError, ArcoordError)


def _boom(conn: sqlite3.Connection) -> None:
    raise ValueError("the data does not fit")


@pytest.mark.parametrize("failing", [
    Migration(2, ("CREATE TABLE landmarks (id INTEGER PRIMARY KEY)", "UPDATE items SET tag = 'v2'",
                  "ALTER TABLE no_such_table ADD COLUMN x")),
    Migration(2, ("CREATE TABLE landmarks (id INTEGER PRIMARY KEY)", "UPDATE items SET tag = 'v2'"), apply=_boom),
], ids=["sql", "python"])
def test_a_failing_migration_leaves_the_previous_version_and_data_intact(tmp_path, failing):
    path = tmp_path / "items.db"
    with open_store(path, ITEMS) as store, store.transaction() as conn:
        conn.executemany("INSERT INTO items (tag) VALUES (?)", [("a",), ("b",)])
    with pytest.raises(StoreError, match="migration 2 of schema 'items' failed.*stays at version 1"):
        open_store(path, Schema("items", (*ITEMS.migrations, failing)))
    with open_store(path, ITEMS) as store, store.read() as conn:
        assert store.version == 1
        assert conn.execute("SELECT tag FROM items ORDER BY id").fetchall() == [("a",), ("b",)]
        assert conn.execute("SELECT name FROM sqlite_master WHERE name = 'landmarks'").fetchall() == []


def test_a_migration_that_commits_itself_is_refused(tmp_path):
    commits = Migration(2, apply=lambda conn: conn.execute("COMMIT"))
    with pytest.raises(StoreError, match="ended its transaction itself"):
        open_store(tmp_path / "items.db", Schema("items", (*ITEMS.migrations, commits)))


# ----------------------------------------------------------------------------------------------
# Transactions


def test_a_transaction_rolls_back_on_an_exception_and_the_store_stays_usable(tmp_path):
    with open_store(tmp_path / "items.db", ITEMS) as store:
        with pytest.raises(RuntimeError, match="halfway"), store.transaction() as conn:
            conn.execute("INSERT INTO items (tag) VALUES ('lost')")
            raise RuntimeError("halfway")
        assert count_items(store) == 0
        with store.transaction() as conn:
            conn.execute("INSERT INTO items (tag) VALUES ('kept')")
        assert count_items(store) == 1


def test_a_file_store_runs_in_wal_mode_with_foreign_keys_on(tmp_path):
    with open_store(tmp_path / "items.db", ITEMS) as store, store.read() as conn:
        assert conn.execute("PRAGMA journal_mode").fetchone() == ("wal",)
        assert conn.execute("PRAGMA synchronous").fetchone() == (1,)  # NORMAL
        assert conn.execute("PRAGMA foreign_keys").fetchone() == (1,)


def test_a_write_inside_read_raises_and_nesting_a_transaction_is_refused(tmp_path):
    with open_store(tmp_path / "items.db", ITEMS) as store:
        with pytest.raises(sqlite3.OperationalError, match="readonly"), store.read() as conn:
            conn.execute("INSERT INTO items (tag) VALUES ('x')")
        with store.transaction() as conn:
            conn.execute("INSERT INTO items (tag) VALUES ('x')")
            with store.read() as inner:  # sees the open transaction's own write
                assert inner.execute("SELECT count(*) FROM items").fetchone() == (1,)
            with pytest.raises(StoreError, match="cannot be nested"), store.transaction():
                pass
        assert count_items(store) == 1


def test_a_closed_store_says_so(tmp_path):
    store = open_store(tmp_path / "items.db", ITEMS)
    store.close()
    store.close()
    with pytest.raises(StoreError, match="items.db is closed"), store.read():
        pass


def test_an_in_memory_store_works_and_leaves_no_file(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with open_store(None, log_schema(3)) as store:
        assert store.path is None and store.version == 3 and applied(store) == ["m1", "m2", "m3"]
        with store.transaction() as conn:
            conn.execute("INSERT INTO keyframes (descriptor) VALUES (?)", (MARKER,))
        with store.read() as conn:
            assert conn.execute("SELECT descriptor FROM keyframes").fetchone() == (MARKER,)
    assert list(tmp_path.iterdir()) == []


_WRITER = textwrap.dedent(
    """
    import sys
    from arcoord.common.sqlstore import Migration, Schema, open_store

    schema = Schema("items", (Migration(1, ("CREATE TABLE items (id INTEGER PRIMARY KEY, tag TEXT, data BLOB)",)),))
    store = open_store(sys.argv[1], schema, sys.argv[2] or None)
    i = 0
    while True:
        with store.transaction() as conn:
            conn.execute("INSERT INTO items (id, tag, data) VALUES (?, 'row', ?)", (i, bytes(4000)))
        print(i, flush=True)  # printed only once row i is committed
        i += 1
    """
)


@pytest.mark.parametrize("key", ["", KEY], ids=["plain", "encrypted"])
def test_committed_rows_survive_a_writer_killed_with_sigkill(tmp_path, key):
    path = tmp_path / "items.db"
    writer = subprocess.Popen([sys.executable, "-c", _WRITER, str(path), key], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    try:
        last = -1
        while last < 300:
            line = writer.stdout.readline()
            assert line, writer.stderr.read()
            last = int(line)
        writer.send_signal(signal.SIGKILL)  # most likely mid-transaction: it writes without a pause
        writer.wait(timeout=10)
    finally:
        if writer.poll() is None:
            writer.kill()
        writer.stdout.close()
        writer.stderr.close()
    assert writer.returncode == -signal.SIGKILL
    with open_store(path, ITEMS, key) as store, store.read() as conn:
        ids = [i for (i,) in conn.execute("SELECT id FROM items ORDER BY id")]
        assert conn.execute("PRAGMA integrity_check").fetchone() == ("ok",)
    assert len(ids) >= last + 1 and ids == list(range(len(ids)))


def test_one_transaction_of_ten_thousand_40_kb_blobs(tmp_path):
    blob = os.urandom(40_000)
    with open_store(tmp_path / "blobs.db", ITEMS) as store:
        started = time.perf_counter()
        with store.transaction() as conn:
            conn.executemany("INSERT INTO items (tag, data) VALUES ('kf', ?)", ((blob,) for _ in range(10_000)))
        elapsed_s = time.perf_counter() - started
        with store.read() as conn:
            assert conn.execute("SELECT count(*), sum(length(data)) FROM items").fetchone() == (10_000, 400_000_000)
            assert conn.execute("SELECT data FROM items WHERE id = 5000").fetchone() == (blob,)
    print(f"10,000 x 40 KB in one transaction: {elapsed_s:.2f} s")


# ----------------------------------------------------------------------------------------------
# Threads


@pytest.mark.parametrize("stores", ["one shared store", "two stores on one file"])
def test_two_threads_writing_concurrently_lose_nothing(tmp_path, stores):
    counter = Schema("counter", (Migration(1, (
        "CREATE TABLE counter (n INTEGER NOT NULL)", "INSERT INTO counter (n) VALUES (0)",
        "CREATE TABLE writes (id INTEGER PRIMARY KEY, writer INTEGER NOT NULL, i INTEGER NOT NULL)")),))
    path = tmp_path / "counter.db"
    first = open_store(path, counter)
    second = first if stores == "one shared store" else open_store(path, counter)
    per_writer = 300
    start = threading.Barrier(3)
    errors: list[BaseException] = []
    writing = [True]

    def write(store, writer: int) -> None:
        try:
            start.wait()
            for i in range(per_writer):
                with store.transaction() as conn:  # a read-modify-write: lost updates would show in the counter
                    (n,) = conn.execute("SELECT n FROM counter").fetchone()
                    conn.execute("UPDATE counter SET n = ?", (n + 1,))
                    conn.execute("INSERT INTO writes (writer, i) VALUES (?, ?)", (writer, i))
        except BaseException as e:
            errors.append(e)

    def check_snapshots() -> None:
        try:
            start.wait()
            while writing[0]:
                with first.read() as conn:  # one snapshot: the counter always equals the rows written
                    (n,) = conn.execute("SELECT n FROM counter").fetchone()
                    assert conn.execute("SELECT count(*) FROM writes").fetchone() == (n,)
        except BaseException as e:
            errors.append(e)

    writers = [threading.Thread(target=write, args=(store, k)) for k, store in enumerate((first, second))]
    reader = threading.Thread(target=check_snapshots)
    for thread in (*writers, reader):
        thread.start()
    for thread in writers:
        thread.join(timeout=120)
    writing[0] = False
    reader.join(timeout=30)
    try:
        assert errors == []
        with first.read() as conn:
            assert conn.execute("SELECT n FROM counter").fetchone() == (2 * per_writer,)
            for writer in (0, 1):
                rows = conn.execute("SELECT i FROM writes WHERE writer = ? ORDER BY id", (writer,)).fetchall()
                assert [i for (i,) in rows] == list(range(per_writer))
    finally:
        first.close()
        second.close()


# ----------------------------------------------------------------------------------------------
# Encryption at rest


def file_bytes(folder: Path) -> bytes:
    """Every byte of every file in ``folder``: the database, its WAL and shared-memory index."""
    return b"".join(p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file())


def write_marker(path: Path, key: str | None) -> None:
    with open_store(path, ITEMS, key) as store:
        with store.transaction() as conn:
            conn.executemany("INSERT INTO items (tag, data) VALUES (?, ?)",
                             [(MARKER.decode(), MARKER * 50) for _ in range(20)])
        if key:
            assert MARKER not in file_bytes(path.parent)  # while open, with the rows still in the WAL


def test_an_encrypted_file_holds_no_plaintext_and_reopens_with_its_key(tmp_path):
    path = tmp_path / "enc" / "items.db"
    write_marker(path, KEY)
    stored = file_bytes(path.parent)
    assert MARKER not in stored and b"arcoord_schema" not in stored and b"SQLite format 3" not in stored
    with open_store(path, ITEMS, KEY) as store, store.read() as conn:
        assert conn.execute("SELECT tag, data FROM items").fetchall() == [(MARKER.decode(), MARKER * 50)] * 20

    # the same write without a key holds the plaintext: the check above can see it
    write_marker(tmp_path / "plain" / "items.db", None)
    assert MARKER in file_bytes(tmp_path / "plain")


def test_an_encrypted_file_without_a_key_or_with_a_wrong_or_short_one_is_refused(tmp_path):
    path = tmp_path / "items.db"
    write_marker(path, KEY)
    with pytest.raises(StoreError, match=r"items\.db is encrypted.*: set ARCOORD_STORE_KEY"):
        open_store(path, ITEMS)
    with pytest.raises(StoreError, match=r"items\.db cannot be read with this ARCOORD_STORE_KEY"):
        open_store(path, ITEMS, OTHER_KEY)
    with pytest.raises(StoreError, match="ARCOORD_STORE_KEY must be at least 32 characters.*not 31"):
        open_store(path, ITEMS, KEY[:31])
    with open_store(path, ITEMS, KEY) as store:  # the refusals left the file as it was
        assert count_items(store) == 20


def test_a_plain_file_opened_with_a_key_is_refused(tmp_path):
    path = tmp_path / "items.db"
    write_marker(path, None)
    with pytest.raises(StoreError, match=r"items\.db is not encrypted"):
        open_store(path, ITEMS, KEY)
    with open_store(path, ITEMS) as store:
        assert count_items(store) == 20


def test_an_encrypted_store_raises_the_standard_librarys_errors(tmp_path):
    unique = Schema("u", (Migration(1, ("CREATE TABLE u (name TEXT UNIQUE)",)),))
    with open_store(tmp_path / "u.db", unique, KEY) as store:
        with store.transaction() as conn:
            conn.execute("INSERT INTO u VALUES ('a')")
        with pytest.raises(sqlite3.IntegrityError, match="UNIQUE") as caught, store.transaction() as conn:
            conn.execute("INSERT INTO u VALUES ('b')")
            conn.execute("INSERT INTO u VALUES ('a')")
        assert caught.value.sqlite_errorname == caught.value.__cause__.sqlite_errorname == "SQLITE_CONSTRAINT"
        with store.read() as conn:
            assert conn.execute("SELECT name FROM u").fetchall() == [("a",)]


def test_an_empty_key_means_no_encryption_and_the_kdf_is_rfc_5869_hkdf_sha256(tmp_path):
    path = tmp_path / "items.db"
    write_marker(path, "")
    assert MARKER in file_bytes(tmp_path)
    # RFC 5869, test case 1: the first 32 bytes of its OKM
    assert _hkdf_sha256(bytes([0x0B] * 22), bytes(range(13)), bytes(range(0xF0, 0xFA))).hex() == (
        "3cb25f25faacd57a90434f64d0362f2a2d2d0a90cf1a5a4c5db02d56ecc4c5bf")
    assert sqlcipher_raw_key(KEY) == _hkdf_sha256(KEY.encode(), KDF_SALT, KDF_INFO)
    assert len(sqlcipher_raw_key(KEY)) == 32 and sqlcipher_raw_key(KEY) != sqlcipher_raw_key(OTHER_KEY)
