"""The client against a real server: Arrow upsert from numpy/pandas, queries, export, jobs,
errors and retries."""

import http.server
import json
import threading

import numpy as np
import pandas as pd
import pyarrow as pa
import pytest

from safeauto import Client, SafeAutoError

PREDS = ["HCSStop", "HCSKeep", "SolidRedLight"]


def synthetic(n, seed=0):
    rng = np.random.default_rng(seed)
    ids = [f"s{i}" for i in range(n)]
    video = rng.standard_normal((n, 1024)).astype(np.float32)
    control = rng.standard_normal((n, 28))  # float64: the client converts
    predicates = [[PREDS[i % 3]] for i in range(n)]
    text = [f"scene {i}" for i in range(n)]
    payload = pd.DataFrame({"clip": [f"c{i}" for i in range(n)], "frame": np.arange(n)})
    return ids, video, control, predicates, text, payload


def test_upsert_query_export_round_trip(client, collection):
    ids, video, control, predicates, text, payload = synthetic(1500)
    n = client.upsert(
        collection, ids, video=video, control=control, predicates=predicates, text=text,
        payload=payload, batch_size=400,
    )
    assert n == 1500
    assert client.collection(collection)["experiences"] == 1500
    e = client.get(collection, "s7")
    assert e["payload"] == {"clip": "c7", "frame": 7}
    assert e["predicates"] == ["HCSKeep"]
    np.testing.assert_array_equal(np.asarray(e["video"], dtype=np.float32), video[7])

    hits = client.query(collection, video=video[7], control=control[7], predicates=["HCSKeep"], k=5, exact=True)
    assert hits[0]["id"] == "s7"
    assert len(hits) == 5
    hits = client.query(collection, video=video[7], control=control[7], k=3, filter={"exclude_ids": ["s7"]})
    assert "s7" not in [h["id"] for h in hits]

    batch = client.query_batch(collection, video=video[:4], control=control[:4], k=2, exact=True)
    assert [b[0]["id"] for b in batch] == ["s0", "s1", "s2", "s3"]

    table = client.export_arrow(collection)
    assert isinstance(table, pa.Table)
    assert table.num_rows == 1500
    df = table.to_pandas()
    row = df.set_index("id").loc["s11"]
    np.testing.assert_array_equal(np.stack(row["video"]).astype(np.float32), video[11])
    assert json.loads(row["payload"]) == {"clip": "c11", "frame": 11}

    batches = list(client.scroll(collection, batch_size=500))
    assert [b.num_rows for b in batches] == [500, 500, 500]
    stop = client.export_arrow(collection, predicates=["HCSStop"], with_embedding=True)
    assert stop.num_rows == 500
    assert "embedding" in stop.column_names
    # A query's filter selects the exported rows: frames 100..199 among the HCSStop ones.
    picked = client.export_arrow(collection, filter={
        "must": [{"key": "payload.frame", "range": {"gte": 100, "lt": 200}}],
        "must_not": [{"predicate": "HCSKeep"}, {"predicate": "SolidRedLight"}],
    })
    expect = sorted(ids[i] for i in range(100, 200) if PREDS[i % 3] == "HCSStop")
    assert sorted(picked.column("id").to_pylist()) == expect
    with pytest.raises(SafeAutoError) as err:
        client.export_arrow(collection, filter={"must": [{"nope": 1}]})
    assert err.value.status == 400 and err.value.field.startswith("filter")

    # The export goes back in unchanged.
    client.create_collection(collection + "copy")
    assert client.upsert_arrow(collection + "copy", table, batch_size=700) == 1500
    assert client.get(collection + "copy", "s11") == client.get(collection, "s11")


def test_errors_carry_code_message_and_field(client, collection):
    ids, video, control, predicates, _, _ = synthetic(10)
    with pytest.raises(SafeAutoError) as e:
        client.upsert(collection, ids, video=video[:, :512], control=control)
    assert (e.value.code, e.value.field, e.value.status) == ("dimension_mismatch", "experiences[0].video", 400)
    bad = control.copy()
    bad[3, 4] = np.nan
    with pytest.raises(SafeAutoError) as e:
        client.upsert(collection, ids, control=bad)
    assert (e.value.code, e.value.field) == ("non_finite", "experiences[3].control[4]")
    with pytest.raises(SafeAutoError) as e:
        client.upsert(collection, ids, video=video)
    assert (e.value.code, e.value.field) == ("missing_field", "experiences[0].control")
    with pytest.raises(SafeAutoError) as e:
        client.upsert(collection, ids, control=control, predicates=[["Nope"]] * 10)
    assert e.value.code == "unknown_predicate"
    assert client.collection(collection)["experiences"] == 0
    with pytest.raises(SafeAutoError) as e:
        client.collection("does-not-exist")
    assert e.value.status == 404


def test_concurrent_upsert_stores_every_batch_and_names_the_failed_row(client, collection):
    ids, video, control, predicates, text, payload = synthetic(900, seed=3)
    n = client.upsert(
        collection, ids, video=video, control=control, predicates=predicates, text=text,
        payload=payload, batch_size=100, concurrency=3,
    )
    assert n == 900
    assert client.collection(collection)["experiences"] == 900
    e = client.get(collection, "s555")
    np.testing.assert_array_equal(np.asarray(e["video"], dtype=np.float32), video[555])
    assert e["payload"] == {"clip": "c555", "frame": 555}

    # A bad row in the fifth request: named within its request, the request by its first row.
    bad = control.copy()
    bad[437, 5] = np.nan
    fresh = [f"t{i}" for i in range(900)]
    with pytest.raises(SafeAutoError) as err:
        client.upsert(collection, fresh, video=video, control=bad, batch_size=100, concurrency=3)
    assert (err.value.code, err.value.field, err.value.first_row) == (
        "non_finite", "experiences[37].control[5]", 400)
    # Every request before it is stored, none of it; later ones only if they were in flight.
    stored = client.collection(collection)["experiences"] - 900
    assert 400 <= stored <= 900 - 100 and stored % 100 == 0
    assert client.get(collection, "t399")["id"] == "t399"
    with pytest.raises(SafeAutoError) as err:
        client.get(collection, "t437")
    assert err.value.status == 404
    with pytest.raises(ValueError):
        client.upsert(collection, ["x"], control=control[:1], concurrency=0)


def test_build_index_wait_and_verify(client, collection):
    ids, video, control, predicates, _, _ = synthetic(300, seed=1)
    client.upsert(collection, ids, video=video, control=control, predicates=predicates)
    job = client.wait(client.build_index(collection, m=8, ef_construction=50, seed=1))
    assert job["state"] == "succeeded"
    hits = client.query(collection, video=video[3], control=control[3], predicates=predicates[3], k=3)
    assert hits[0]["id"] == "s3"
    v = client.verify(collection, ["Accelerate"], ["SolidRedLight", "HCSKeep"])
    assert v["consistent"] is False
    assert v["hard_violation"] is True


class _Flaky(http.server.BaseHTTPRequestHandler):
    """Answers 503 to the first two requests, then what an ingest answers."""

    calls = 0

    def do_POST(self):
        self.rfile.read(int(self.headers["content-length"]))
        type(self).calls += 1
        if type(self).calls <= 2:
            body, status = b'{"error": {"code": "overloaded", "message": "busy"}}', 503
        else:
            body, status = b'{"accepted": 3}', 200
        self.send_response(status)
        self.send_header("content-type", "application/json")
        self.send_header("content-length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *a):
        pass


def test_retries_503_then_succeeds_and_gives_up_on_a_dead_port():
    srv = http.server.HTTPServer(("127.0.0.1", 0), _Flaky)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    try:
        c = Client(f"http://127.0.0.1:{srv.server_address[1]}", backoff=0.01)
        assert c.upsert("x", ["a", "b", "c"], control=np.zeros((3, 28))) == 3
        assert _Flaky.calls == 3
        _Flaky.calls = -10
        c.retries = 1
        with pytest.raises(SafeAutoError) as e:
            c.upsert("x", ["a"], control=np.zeros((1, 28)))
        assert (e.value.code, e.value.status) == ("overloaded", 503)
    finally:
        srv.shutdown()
        srv.server_close()
    dead = Client(f"http://127.0.0.1:{srv.server_address[1]}", retries=2, backoff=0.01)
    with pytest.raises(SafeAutoError) as e:
        dead.collection("x")
    assert e.value.code == "connection_failed"
