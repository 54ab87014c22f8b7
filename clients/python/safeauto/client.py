"""The safeauto-db HTTP client: numpy/pandas in (sent as Arrow IPC), hits and Arrow tables out."""

from __future__ import annotations

import io
import json
import time
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from typing import Any, Callable, Dict, Iterator, List, Mapping, Optional, Sequence, Union

import httpx
import numpy as np
import pyarrow as pa

ARROW_STREAM = "application/vnd.apache.arrow.stream"

Vectors = Union[np.ndarray, Sequence[Optional[Sequence[float]]]]
Payload = Union[Sequence[Optional[Mapping[str, Any]]], "pandas.DataFrame"]  # noqa: F821


class SafeAutoError(Exception):
    """Any failure: the server's error envelope (``code``, ``message``, ``field``) or a
    transport failure after the retries (``code`` ``connection_failed``)."""

    def __init__(
        self,
        code: str,
        message: str,
        field: Optional[str] = None,
        status: Optional[int] = None,
        index: Optional[int] = None,
    ) -> None:
        super().__init__(f"{code}: {message}" + (f" (field {field})" if field else ""))
        self.code = code
        self.message = message
        self.field = field
        self.status = status
        self.index = index
        # For a failed upsert request: its first row in the call (experiences[i] is row
        # first_row + i).
        self.first_row = 0


def _error_from(resp: httpx.Response) -> SafeAutoError:
    try:
        e = resp.json()["error"]
        return SafeAutoError(
            e.get("code", "error"),
            e.get("message", ""),
            e.get("field"),
            resp.status_code,
            e.get("index"),
        )
    except (ValueError, KeyError, TypeError):
        return SafeAutoError("http_error", resp.text[:500], None, resp.status_code)


def _float_list(values: Vectors, n: int, name: str) -> pa.Array:
    """Rows of vectors as ``FixedSizeList<float32>``; a ``None`` row is an absent modality."""
    if isinstance(values, np.ndarray):
        if values.ndim != 2 or values.shape[0] != n:
            raise SafeAutoError(
                "invalid_value", f"{name}: expected shape ({n}, dim), got {values.shape}", name
            )
        flat = pa.array(np.ascontiguousarray(values, dtype=np.float32).ravel())
        return pa.FixedSizeListArray.from_arrays(flat, values.shape[1])
    rows = list(values)
    if len(rows) != n:
        raise SafeAutoError("invalid_value", f"{name}: {len(rows)} rows for {n} ids", name)
    dims = {len(r) for r in rows if r is not None}
    if len(dims) > 1:
        return pa.array(rows, type=pa.list_(pa.float32()))
    return pa.array(rows, type=pa.list_(pa.float32(), dims.pop() if dims else 1))


def _record_batch(
    ids: Sequence[str],
    vectors: Mapping[str, Vectors],
    predicates: Optional[Sequence[Optional[Sequence[str]]]],
    text: Optional[Sequence[Optional[str]]],
    payload: Optional[Payload],
) -> pa.RecordBatch:
    n = len(ids)
    cols: Dict[str, pa.Array] = {"id": pa.array([str(i) for i in ids], type=pa.string())}
    for name, v in vectors.items():
        if v is not None:
            cols[name] = _float_list(v, n, name)
    if predicates is not None:
        cols["predicates"] = pa.array(
            [list(p) if p is not None else None for p in predicates], type=pa.list_(pa.string())
        )
    if text is not None:
        cols["text"] = pa.array(list(text), type=pa.string())
    if payload is not None:
        if hasattr(payload, "columns") and hasattr(payload, "iloc"):
            # A DataFrame: its columns become payload fields.
            t = pa.Table.from_pandas(payload, preserve_index=False)
            for name, col in zip(t.column_names, t.columns):
                cols[name] = col.combine_chunks()
        else:
            cols["payload"] = pa.array(
                [json.dumps(p) if p is not None else None for p in payload], type=pa.string()
            )
    return pa.RecordBatch.from_arrays(list(cols.values()), names=list(cols.keys()))


def _ipc(batch: pa.RecordBatch) -> bytes:
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, batch.schema) as w:
        w.write_batch(batch)
    return sink.getvalue().to_pybytes()


class _Body(io.RawIOBase):
    """A streamed response body as a file, for ``pyarrow.ipc.open_stream``."""

    def __init__(self, chunks: Iterator[bytes]) -> None:
        self._chunks = chunks
        self._buf = b""

    def readable(self) -> bool:
        return True

    def readinto(self, b: Any) -> int:
        while not self._buf:
            try:
                self._buf = next(self._chunks)
            except StopIteration:
                return 0
            except httpx.HTTPError as e:
                raise SafeAutoError("export_interrupted", f"the export stream broke off: {e}")
        n = min(len(b), len(self._buf))
        b[:n] = self._buf[:n]
        self._buf = self._buf[n:]
        return n


def _slice(v: Any, a: int, b: int) -> Any:
    if v is None:
        return None
    if hasattr(v, "iloc"):
        return v.iloc[a:b]
    return v[a:b]


class Client:
    """A connection to a safeauto-db server.

    Requests that fail to connect, or that the server answers 503 (overloaded, draining, a
    collection still opening), are retried ``retries`` times with exponential backoff starting
    at ``backoff`` seconds (or the server's ``Retry-After``). Every other failure raises
    :class:`SafeAutoError` with the server's code, message and field.
    """

    def __init__(
        self,
        url: str,
        api_key: Optional[str] = None,
        timeout: float = 120.0,
        retries: int = 5,
        backoff: float = 0.2,
    ) -> None:
        headers = {"authorization": f"Bearer {api_key}"} if api_key else {}
        self._http = httpx.Client(base_url=url.rstrip("/"), timeout=timeout, headers=headers)
        self.retries = retries
        self.backoff = backoff

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -- transport ---------------------------------------------------------------------------

    def _send(self, method: str, path: str, stream: bool = False, **kw: Any) -> httpx.Response:
        delay = self.backoff
        for attempt in range(self.retries + 1):
            last = attempt == self.retries
            try:
                req = self._http.build_request(method, path, **kw)
                resp = self._http.send(req, stream=stream)
            except httpx.TransportError as e:
                if last:
                    raise SafeAutoError(
                        "connection_failed", f"{method} {path}: {e} (after {attempt} retries)"
                    ) from e
                time.sleep(delay)
                delay *= 2
                continue
            if resp.status_code == 503 and not last:
                wait = resp.headers.get("retry-after")
                resp.close()
                try:
                    time.sleep(max(float(wait), delay) if wait else delay)
                except ValueError:
                    time.sleep(delay)
                delay *= 2
                continue
            if resp.is_error:
                if stream:
                    resp.read()
                    resp.close()
                raise _error_from(resp)
            return resp
        raise SafeAutoError("connection_failed", f"{method} {path}: no attempt made")

    def _json(self, method: str, path: str, body: Any = None) -> Any:
        kw: Dict[str, Any] = {}
        if body is not None:
            kw["json"] = body
        elif method in ("POST", "PUT"):
            kw["json"] = {}
        return self._send(method, path, **kw).json()

    # -- collections and experiences -----------------------------------------------------------

    def create_collection(self, name: str, schema: Union[str, Mapping[str, Any]] = "bddx") -> dict:
        """Create a collection with a built-in schema name (``bddx``, ``drivelm``) or an
        inline schema document."""
        return self._json("POST", "/v1/collections", {"name": name, "schema": schema})

    def collection(self, name: str) -> dict:
        """Schema, counts, embedder and storage state of a collection."""
        return self._json("GET", f"/v1/collections/{name}")

    def list_collections(self) -> List[str]:
        """The names of the collections."""
        return self._json("GET", "/v1/collections")["collections"]

    def get(self, collection: str, id: str) -> dict:
        """One experience, in the ingest format."""
        return self._json("GET", f"/v1/collections/{collection}/experiences/{id}")

    def delete(self, collection: str, id: str) -> dict:
        return self._json("DELETE", f"/v1/collections/{collection}/experiences/{id}")

    def upsert(
        self,
        collection: str,
        ids: Sequence[str],
        video: Optional[Vectors] = None,
        control: Optional[Vectors] = None,
        predicates: Optional[Sequence[Optional[Sequence[str]]]] = None,
        text: Optional[Sequence[Optional[str]]] = None,
        payload: Optional[Payload] = None,
        batch_size: int = 2000,
        progress: bool = False,
        concurrency: int = 1,
        **modalities: Vectors,
    ) -> int:
        """Insert or replace experiences, ``batch_size`` per request, sent as Arrow IPC.

        ``video``/``control`` (and any other modality of the schema, by keyword) are 2-D arrays
        with one row per id, or sequences whose ``None`` rows leave the modality out.
        ``payload`` is a list of dicts or a DataFrame whose columns become payload fields. Each
        request is all-or-nothing and answered once durable; a failed request raises
        :class:`SafeAutoError` naming the row (``experiences[i]`` within that request; its
        ``first_row`` is that request's first row in this call) and column, with the earlier
        requests already stored. ``concurrency`` requests are in flight at once (the next batch
        is encoded while they are): after a failure no further request is sent and those in
        flight finish, so with ``concurrency > 1`` some requests after the failed one may be
        stored too. Returns the experiences accepted.
        """
        n = len(ids)
        vectors = {"video": video, "control": control, **modalities}
        bar = None
        if progress:
            try:
                from tqdm.auto import tqdm

                bar = tqdm(total=n, unit="exp", desc=f"upsert {collection}")
            except ImportError:
                bar = None
        step = max(1, batch_size)

        def batches() -> Iterator[pa.RecordBatch]:
            for a in range(0, n, step):
                b = min(n, a + step)
                yield _record_batch(
                    ids[a:b],
                    {k: _slice(v, a, b) for k, v in vectors.items()},
                    _slice(predicates, a, b),
                    _slice(text, a, b),
                    _slice(payload, a, b),
                )

        try:
            return self._post_batches(
                collection, batches(), concurrency, bar.update if bar is not None else None
            )
        finally:
            if bar is not None:
                bar.close()

    def upsert_arrow(
        self,
        collection: str,
        data: Union[pa.Table, pa.RecordBatch],
        batch_size: int = 2000,
        concurrency: int = 1,
    ) -> int:
        """Insert or replace experiences given as Arrow data in the ingest columns (``id``, one
        float-list column per modality, ``predicates``, ``text``, ``payload`` or payload
        columns), e.g. a table from :meth:`export_arrow`. Requests and failures as in
        :meth:`upsert`. Returns the experiences accepted."""
        table = pa.Table.from_batches([data]) if isinstance(data, pa.RecordBatch) else data
        return self._post_batches(
            collection, iter(table.to_batches(max_chunksize=max(1, batch_size))), concurrency, None
        )

    def _post_batches(
        self,
        collection: str,
        batches: Iterator[pa.RecordBatch],
        concurrency: int,
        done: Optional[Callable[[int], Any]],
    ) -> int:
        """Send each batch as one request, ``concurrency`` at a time, in order of the rows."""
        if concurrency < 1:
            raise ValueError(f"concurrency must be at least 1, got {concurrency}")
        accepted = 0
        first = 0
        with ThreadPoolExecutor(max_workers=concurrency) as pool:
            in_flight: Dict[Future, int] = {}
            failed: Optional[SafeAutoError] = None

            def settle(which: Any) -> None:
                nonlocal accepted, failed
                for f in which:
                    rows = in_flight.pop(f)
                    try:
                        accepted += f.result()
                    except SafeAutoError as e:
                        # The first failure in row order is the one reported.
                        if failed is None or e.first_row < failed.first_row:
                            failed = e
                        continue
                    if done is not None:
                        done(rows)

            for batch in batches:
                if failed is not None:
                    break
                in_flight[pool.submit(self._post_batch, collection, batch, first)] = batch.num_rows
                first += batch.num_rows
                if len(in_flight) >= concurrency:
                    settle(wait(in_flight, return_when=FIRST_COMPLETED).done)
            settle(wait(in_flight).done)
        if failed is not None:
            raise failed
        return accepted

    def _post_batch(self, collection: str, batch: pa.RecordBatch, first_row: int = 0) -> int:
        try:
            r = self._send(
                "POST",
                f"/v1/collections/{collection}/experiences",
                content=_ipc(batch),
                headers={"content-type": ARROW_STREAM},
            ).json()
        except SafeAutoError as e:
            e.first_row = first_row
            raise
        return int(r["accepted"])

    # -- queries -----------------------------------------------------------------------------

    @staticmethod
    def _query_body(
        vectors: Mapping[str, Any],
        predicates: Optional[Sequence[str]],
        k: int,
        filter: Optional[Mapping[str, Any]],
        exact: Optional[bool],
        ef: Optional[int],
    ) -> dict:
        body: Dict[str, Any] = {"k": k}
        for name, v in vectors.items():
            if v is not None:
                body[name] = np.asarray(v, dtype=np.float32).tolist()
        if predicates is not None:
            body["predicates"] = list(predicates)
        if filter is not None:
            body["filter"] = dict(filter)
        if exact is not None:
            body["exact"] = exact
        if ef is not None:
            body["ef"] = ef
        return body

    def query(
        self,
        collection: str,
        video: Optional[Sequence[float]] = None,
        control: Optional[Sequence[float]] = None,
        predicates: Optional[Sequence[str]] = None,
        k: int = 10,
        filter: Optional[Mapping[str, Any]] = None,
        exact: Optional[bool] = None,
        ef: Optional[int] = None,
        **modalities: Sequence[float],
    ) -> List[dict]:
        """The top-``k`` experiences most like the query: a list of hits (``id``, ``score``,
        ``predicates``, ``payload``). ``filter`` takes ``exclude_ids``, ``exclude_payload``
        and ``must_have``."""
        body = self._query_body(
            {"video": video, "control": control, **modalities}, predicates, k, filter, exact, ef
        )
        return self._json("POST", f"/v1/collections/{collection}/query", body)["hits"]

    def query_batch(
        self,
        collection: str,
        video: Optional[np.ndarray] = None,
        control: Optional[np.ndarray] = None,
        predicates: Optional[Sequence[Sequence[str]]] = None,
        k: int = 10,
        filter: Optional[Mapping[str, Any]] = None,
        exact: Optional[bool] = None,
        **modalities: np.ndarray,
    ) -> List[List[dict]]:
        """One query per row of the 2-D arrays (all of the same length); the hits of each."""
        vectors = {"video": video, "control": control, **modalities}
        lengths = {len(v) for v in vectors.values() if v is not None}
        if predicates is not None:
            lengths.add(len(predicates))
        if len(lengths) != 1:
            raise SafeAutoError("invalid_value", f"rows per input differ or are absent: {lengths}")
        n = lengths.pop()
        queries = [
            self._query_body(
                {m: (v[i] if v is not None else None) for m, v in vectors.items()},
                predicates[i] if predicates is not None else None,
                k,
                filter,
                exact,
                None,
            )
            for i in range(n)
        ]
        r = self._json("POST", f"/v1/collections/{collection}/query/batch", {"queries": queries})
        return [res["hits"] for res in r["results"]]

    # -- export ------------------------------------------------------------------------------

    def scroll(
        self,
        collection: str,
        with_embedding: bool = False,
        predicates: Optional[Sequence[str]] = None,
        batch_size: Optional[int] = None,
        filter: Optional[Mapping[str, Any]] = None,
    ) -> Iterator[pa.RecordBatch]:
        """Every experience, as the export stream's record batches, read as they arrive (the
        columns Arrow ingest takes; ``with_embedding`` adds the unified ``embedding``).
        ``predicates`` keeps rows with all of them; ``filter`` is a query's filter
        (``must``/``should``/``must_not``, ``exclude_ids``, ...)."""
        params: Dict[str, Any] = {}
        if with_embedding:
            params["with_embedding"] = "true"
        if predicates:
            params["predicates"] = ",".join(predicates)
        if filter is not None:
            params["filter"] = json.dumps(filter)
        if batch_size:
            params["batch_size"] = batch_size
        resp = self._send(
            "GET", f"/v1/collections/{collection}/export", stream=True, params=params
        )
        try:
            reader = pa.ipc.open_stream(io.BufferedReader(_Body(resp.iter_bytes())))
            for batch in reader:
                yield batch
        except pa.ArrowInvalid as e:
            raise SafeAutoError("export_interrupted", f"the export stream is incomplete: {e}")
        finally:
            resp.close()

    def export_arrow(
        self,
        collection: str,
        with_embedding: bool = False,
        predicates: Optional[Sequence[str]] = None,
        filter: Optional[Mapping[str, Any]] = None,
    ) -> pa.Table:
        """The collection (or the rows ``predicates``/``filter`` select) as a ``pyarrow.Table``
        (``.to_pandas()`` for a DataFrame)."""
        batches = list(self.scroll(collection, with_embedding, predicates, filter=filter))
        if not batches:
            # An empty stream still carries its schema; read it again for that.
            resp = self._send("GET", f"/v1/collections/{collection}/export")
            return pa.ipc.open_stream(resp.content).read_all()
        return pa.Table.from_batches(batches)

    # -- jobs, index, training -----------------------------------------------------------------

    def build_index(self, collection: str, **params: Any) -> dict:
        """Start an HNSW index build (``m``, ``ef_construction``, ``threads``, ``seed``,
        ``quantization``); returns the job. Pass it to :meth:`wait`."""
        return self._json("POST", f"/v1/collections/{collection}/index", params)

    def train(self, collection: str, **params: Any) -> dict:
        """Start training the ranking projector; returns the job."""
        return self._json("POST", f"/v1/collections/{collection}/train", params)

    def use_embedder(self, collection: str, model: str) -> dict:
        """Choose the embedder queries use: ``baseline`` or a model id."""
        return self._json("PUT", f"/v1/collections/{collection}/embedder", {"model": model})

    def job(self, job: Union[int, Mapping[str, Any]]) -> dict:
        jid = job["id"] if isinstance(job, Mapping) else int(job)
        return self._json("GET", f"/v1/jobs/{jid}")

    def wait(
        self, job: Union[int, Mapping[str, Any]], timeout: float = 3600.0, poll: float = 0.2
    ) -> dict:
        """Poll a job until it finishes; its final status. A failed or cancelled job raises
        :class:`SafeAutoError` (code ``job_failed`` / ``job_cancelled``)."""
        deadline = time.monotonic() + timeout
        while True:
            j = self.job(job)
            if j["state"] == "succeeded":
                return j
            if j["state"] in ("failed", "cancelled"):
                raise SafeAutoError(f"job_{j['state']}", j.get("error") or j.get("message", ""))
            if time.monotonic() > deadline:
                raise SafeAutoError("timeout", f"job {j['id']} still running after {timeout} s")
            time.sleep(poll)

    # -- safety layer --------------------------------------------------------------------------

    def verify(
        self,
        collection: str,
        mllm_actions: Sequence[str],
        predicates: Sequence[str],
        rules: str = "paper",
        **extra: Any,
    ) -> dict:
        """Judge proposed actions against the MLN rules given the scene's predicates."""
        body = {"mllm_actions": list(mllm_actions), "predicates": list(predicates), "rules": rules}
        body.update(extra)
        return self._json("POST", f"/v1/collections/{collection}/verify", body)

    def drive(self, collection: str, **body: Any) -> dict:
        """Retrieve, ask the server's MLLM, verify and re-prompt; the outcome and its trace.
        ``body`` is the REST drive body (e.g. ``bddx_real=row, k=2``)."""
        return self._json("POST", f"/v1/collections/{collection}/drive", body)

