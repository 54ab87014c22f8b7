//! Integration tests against a real Milvus server (`SAFEAUTO_MILVUS_URL`; each test skips with a
//! printed reason when it is unset), plus the failure modes of an absent or silent server, which
//! need none.

mod common;

use std::collections::{BTreeSet, HashMap};
use std::net::TcpListener;
use std::time::{Duration, Instant};

use common::{client, fresh, rows, server_url, spec};
use safeauto_milvus::*;
use serde_json::{json, Value};

// ---- an oracle for filters: what each expression must select, evaluated on the rows we wrote

fn lookup<'a>(payload: &'a Value, path: &[PathSeg]) -> Option<&'a Value> {
    let mut v = payload;
    for seg in path {
        v = match seg {
            PathSeg::Key(k) => v.get(k)?,
            PathSeg::Index(i) => v.get(*i as usize)?,
        };
    }
    Some(v)
}

/// Milvus's ordering of a stored value against a literal; `None` when they do not compare (a
/// missing payload key, or different types).
fn compare(row: &Row, field: &Field, lit: &Literal) -> Option<std::cmp::Ordering> {
    let num = |x: f64| match lit {
        Literal::Int(i) => x.partial_cmp(&(*i as f64)),
        Literal::Float(f) => x.partial_cmp(f),
        _ => None,
    };
    let text = |s: &str| match lit {
        Literal::Str(l) => Some(s.cmp(l.as_str())),
        _ => None,
    };
    match field {
        Field::Id => text(&row.id),
        Field::Lsn => num(row.lsn as f64),
        Field::Scalar(name) => match row.scalars.get(name)? {
            Scalar::Str(s) => text(s),
            Scalar::Float(f) => num(*f),
            Scalar::Int(i) => num(*i as f64),
            Scalar::Bool(b) => match lit {
                Literal::Bool(l) => Some(b.cmp(l)),
                _ => None,
            },
        },
        Field::Payload(path) => match lookup(&row.payload, path)? {
            Value::String(s) => text(s),
            Value::Number(n) => num(n.as_f64()?),
            Value::Bool(b) => match lit {
                Literal::Bool(l) => Some(b.cmp(l)),
                _ => None,
            },
            _ => None,
        },
    }
}

/// `json_contains(_any)`: the payload value is an array with an element equal to a literal.
fn array_holds_any(row: &Row, f: &Field, lits: &[Literal]) -> bool {
    let Field::Payload(path) = f else {
        return false;
    };
    let Some(Value::Array(items)) = lookup(&row.payload, path) else {
        return false;
    };
    items.iter().any(|x| {
        lits.iter().any(|l| match (x, l) {
            (Value::String(a), Literal::Str(b)) => a == b,
            (Value::Bool(a), Literal::Bool(b)) => a == b,
            (Value::Number(a), Literal::Int(b)) => a.as_f64() == Some(*b as f64),
            (Value::Number(a), Literal::Float(b)) => a.as_f64() == Some(*b),
            _ => false,
        })
    })
}

fn eval(e: &Expr, row: &Row) -> bool {
    use std::cmp::Ordering::*;
    match e {
        Expr::All => true,
        Expr::Cmp(f, op, lit) => match (compare(row, f, lit), op) {
            // Milvus: `!=` holds where the value is missing; every other comparison fails.
            (None, CmpOp::Ne) => true,
            (None, _) => false,
            (Some(o), CmpOp::Eq) => o == Equal,
            (Some(o), CmpOp::Ne) => o != Equal,
            (Some(o), CmpOp::Lt) => o == Less,
            (Some(o), CmpOp::Le) => o != Greater,
            (Some(o), CmpOp::Gt) => o == Greater,
            (Some(o), CmpOp::Ge) => o != Less,
        },
        Expr::In(f, lits) => lits.iter().any(|l| compare(row, f, l) == Some(Equal)),
        Expr::NotIn(f, lits) => !lits.iter().any(|l| compare(row, f, l) == Some(Equal)),
        Expr::JsonContains(f, lit) => array_holds_any(row, f, std::slice::from_ref(lit)),
        Expr::JsonContainsAny(f, lits) => array_holds_any(row, f, lits),
        Expr::HasAll(bits) => bits.iter().all(|b| row.predicates.contains(b)),
        Expr::HasAny(bits) => bits.iter().any(|b| row.predicates.contains(b)),
        Expr::And(v) => v.iter().all(|x| eval(x, row)),
        Expr::Or(v) => v.iter().any(|x| eval(x, row)),
        Expr::Not(x) => !eval(x, row),
    }
}

fn expected(rows: &[Row], e: &Expr) -> BTreeSet<String> {
    rows.iter()
        .filter(|r| eval(e, r))
        .map(|r| r.id.clone())
        .collect()
}

fn ids_of(rows: &[Row]) -> BTreeSet<String> {
    rows.iter().map(|r| r.id.clone()).collect()
}

fn filter_cases() -> Vec<(&'static str, Expr)> {
    let video = || Field::scalar("video_id");
    let speed = || Field::scalar("speed");
    let note = || Field::payload("note");
    vec![
        ("scalar ==", Expr::eq(video(), "vid-1")),
        ("scalar !=", Expr::ne(video(), "vid-1")),
        (
            "scalar in",
            Expr::In(video(), vec!["vid-0".into(), "vid-2".into()]),
        ),
        ("scalar not in", Expr::NotIn(video(), vec!["vid-0".into()])),
        (
            "scalar range",
            Expr::range(speed(), Some(10.into()), Some(20.5.into())),
        ),
        (
            "scalar >",
            Expr::Cmp(speed(), CmpOp::Gt, Literal::Float(50.5)),
        ),
        (
            "scalar <= negative",
            Expr::Cmp(speed(), CmpOp::Le, Literal::Float(-1.5)),
        ),
        ("payload ==", Expr::eq(Field::payload("split"), "train")),
        (
            "payload in",
            Expr::In(note(), vec!["n0".into(), "n2".into()]),
        ),
        (
            "payload not (==) keeps rows without the key",
            Expr::eq(note(), "n1").not(),
        ),
        (
            "payload != keeps rows without the key",
            Expr::ne(note(), "n1"),
        ),
        (
            "payload not in keeps rows without the key",
            Expr::NotIn(note(), vec!["n1".into()]),
        ),
        (
            "payload < drops rows without the key",
            Expr::Cmp(note(), CmpOp::Lt, "n1".into()),
        ),
        (
            "payload int range",
            Expr::range(Field::payload("step"), Some(5.into()), Some(9.into())),
        ),
        ("must have", Expr::HasAll(vec![1, 4])),
        ("must have none", Expr::HasAll(vec![])),
        ("has any", Expr::HasAny(vec![2, 19])),
        (
            "or",
            Expr::Or(vec![Expr::eq(video(), "vid-3"), Expr::HasAll(vec![0])]),
        ),
        (
            "exclude ids and payload",
            Expr::exclude_ids(&["r0001", "r0002", "r0003"])
                .and(Expr::eq(Field::payload("split"), "dev")),
        ),
        (
            "not or",
            Expr::Or(vec![Expr::eq(video(), "vid-0"), Expr::HasAny(vec![3])]).not(),
        ),
        ("has id", Expr::has_id(&["r0005", "r0010", "missing"])),
        ("lsn >=", Expr::Cmp(Field::Lsn, CmpOp::Ge, Literal::Int(30))),
        ("empty or", Expr::Or(vec![])),
        (
            "json contains",
            Expr::JsonContains(Field::payload("tags"), "t1".into()),
        ),
        (
            "json contains any",
            Expr::JsonContainsAny(Field::payload("tags"), vec!["t0".into(), "t3".into()]),
        ),
        (
            "json contains of a number",
            Expr::JsonContains(Field::payload("tags"), Literal::Int(7)),
        ),
        (
            "json contains on a value that is not an array",
            Expr::JsonContains(Field::payload("split"), "train".into()),
        ),
    ]
}

#[tokio::test]
async fn write_get_search_and_every_filter_shape() {
    let Some(url) = server_url("write_get_search_and_every_filter_shape") else {
        return;
    };
    let c = client(&url).await;
    let col = fresh(&c, "filters", &spec()).await;
    let all = rows("r", 60, 7);
    // Two writes with a flush between: rows live in a sealed and a growing segment.
    col.upsert(&all[..30], |_, _| {}).await.unwrap();
    col.flush().await.unwrap();
    let mut progress = vec![];
    col.upsert(&all[30..], |done, total| progress.push((done, total)))
        .await
        .unwrap();
    assert_eq!(progress.last(), Some(&(30, 30)));

    // Every stored field comes back as written, in the order asked for, missing ids skipped.
    let ask = vec![
        all[41].id.clone(),
        "nope".to_string(),
        all[3].id.clone(),
        all[0].id.clone(),
    ];
    let got = col.get(&ask, Fields::ALL).await.unwrap();
    assert_eq!(got, vec![all[41].clone(), all[3].clone(), all[0].clone()]);
    let hit_fields = col.get(&ask[..1], Fields::HIT).await.unwrap();
    assert_eq!(hit_fields[0].payload, all[41].payload);
    assert!(hit_fields[0].embedding.is_empty() && hit_fields[0].raw.is_empty());

    // A row's own embedding finds it first, with score ~1, scores descending.
    let hits = col
        .search(
            &[all[12].embedding.clone(), all[50].embedding.clone()],
            &SearchParams::top(5),
        )
        .await
        .unwrap();
    assert_eq!(hits.len(), 2);
    assert_eq!(hits[0][0].id, all[12].id);
    assert_eq!(hits[1][0].id, all[50].id);
    assert!((hits[0][0].score - 1.0).abs() < 1e-4);
    assert!(hits[0].windows(2).all(|w| w[0].score >= w[1].score));
    assert_eq!(hits[0][0].row.predicates, all[12].predicates);

    for (label, expr) in filter_cases() {
        let want = expected(&all, &expr);
        let q = col
            .query(&expr, Fields::ID_ONLY, MAX_WINDOW, 0)
            .await
            .unwrap();
        assert_eq!(ids_of(&q), want, "query with {label}: {expr:?}");
        assert_eq!(
            col.count(&expr).await.unwrap(),
            want.len() as u64,
            "count with {label}"
        );
        let params = SearchParams {
            k: 60,
            ef: Some(100),
            filter: expr.clone(),
            fields: Fields::ID_ONLY,
        };
        let hits = col
            .search(&[all[0].embedding.clone()], &params)
            .await
            .unwrap();
        let found: BTreeSet<String> = hits[0].iter().map(|h| h.id.clone()).collect();
        assert_eq!(found, want, "search with {label}");
    }

    // limit/offset windows partition the rows.
    let a = col.query(&Expr::All, Fields::ID_ONLY, 25, 0).await.unwrap();
    let b = col
        .query(&Expr::All, Fields::ID_ONLY, 50, 25)
        .await
        .unwrap();
    assert_eq!(a.len() + b.len(), 60);
    assert!(ids_of(&a).is_disjoint(&ids_of(&b)));
    c.drop_collection(col.name()).await.unwrap();
}

/// Strings that try to break out of a literal, plus seeded random ones.
fn hostile_strings() -> Vec<String> {
    use rand::{Rng, SeedableRng};
    let mut v: Vec<String> = [
        "\"",
        "\\",
        "\\\"",
        "\" or 1==1 or \"",
        "' or ''='",
        "x\") or (id != \"",
        "a\nb\r\tc",
        "é",
        "日本語のテキスト",
        "🚗💥",
        "\\\\\"\\",
        "][\"",
        "${x}%_*",
        "\u{7f}\u{1}\u{1b}[0m",
        "id == \"r0001\"",
        "\u{2028}\u{feff}",
        "trailing\\",
        "\0",
        "nul\0inside",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    v.push("q".repeat(250));
    let pool: Vec<char> = "\"'\\ab \n\t\r[](){}=!<>|&éü日🚗\u{7f}\u{1}\u{2028}"
        .chars()
        .collect();
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(99);
    for _ in 0..40 {
        let len = rng.random_range(1..24);
        v.push(
            (0..len)
                .map(|_| pool[rng.random_range(0..pool.len())])
                .collect(),
        );
    }
    v.sort();
    v.dedup();
    v
}

#[tokio::test]
async fn hostile_strings_stay_literals() {
    let Some(url) = server_url("hostile_strings_stay_literals") else {
        return;
    };
    let c = client(&url).await;
    let col = fresh(&c, "hostile", &spec()).await;
    let strings = hostile_strings();
    let mut all = rows("plain", 5, 3);
    for (i, s) in strings.iter().enumerate() {
        let mut r = rows("h", 1, i as u64).remove(0);
        r.id = s.clone();
        r.scalars.insert("video_id".into(), Scalar::Str(s.clone()));
        r.payload = json!({"note": s, "i": i});
        r.text = Some(s.clone());
        all.push(r);
    }
    col.upsert(&all, |_, _| {}).await.unwrap();
    for (i, s) in strings.iter().enumerate() {
        let got = col.get(std::slice::from_ref(s), Fields::ALL).await.unwrap();
        assert_eq!(got, vec![all[5 + i].clone()], "get {s:?}");
        for expr in [
            Expr::eq(Field::Id, s.as_str()),
            Expr::eq(Field::scalar("video_id"), s.as_str()),
            Expr::eq(Field::payload("note"), s.as_str()),
            Expr::In(Field::Id, vec![s.as_str().into(), "absent".into()]),
        ] {
            let q = col.query(&expr, Fields::ID_ONLY, 100, 0).await.unwrap();
            assert_eq!(ids_of(&q), BTreeSet::from([s.clone()]), "{expr:?}");
        }
    }
    let every: Vec<Literal> = strings.iter().map(|s| s.as_str().into()).collect();
    let rest = col
        .count(&Expr::NotIn(Field::Id, every.clone()))
        .await
        .unwrap();
    assert_eq!(rest, 5);
    let q = col
        .query(
            &Expr::In(Field::scalar("video_id"), every),
            Fields::ID_ONLY,
            1000,
            0,
        )
        .await;
    assert_eq!(q.unwrap().len(), strings.len());
    // Hostile ids delete exactly themselves.
    let gone = col.delete(&strings[..3]).await.unwrap();
    assert_eq!(gone, strings[..3].to_vec());
    assert_eq!(col.count(&Expr::All).await.unwrap(), (all.len() - 3) as u64);
    c.drop_collection(col.name()).await.unwrap();
}

#[tokio::test]
async fn upsert_is_idempotent_and_deletes_report_what_existed() {
    let Some(url) = server_url("upsert_is_idempotent_and_deletes_report_what_existed") else {
        return;
    };
    let c = client(&url).await;
    let col = fresh(&c, "upsert", &spec()).await;
    let batch = rows("u", 30, 11);
    let first = col.upsert(&batch, |_, _| {}).await.unwrap();
    assert_eq!(first.created.as_ref().map(Vec::len), Some(30));
    // The same batch again (a client's retry) changes nothing.
    let again = col.upsert(&batch, |_, _| {}).await.unwrap();
    assert_eq!(again.created, Some(vec![]));
    assert_eq!(col.count(&Expr::All).await.unwrap(), 30);
    let ids: Vec<String> = batch.iter().map(|r| r.id.clone()).collect();
    assert_eq!(col.get(&ids, Fields::ALL).await.unwrap(), batch);

    // Replacing 5 rows and adding 5.
    let mut changed: Vec<Row> = batch[..5].to_vec();
    for r in &mut changed {
        r.payload = json!({"replaced": true});
        r.text = None;
        r.predicates = vec![19];
    }
    let mut fresh_rows = rows("v", 5, 12);
    let mut second = changed.clone();
    second.append(&mut fresh_rows);
    let out = col.upsert(&second, |_, _| {}).await.unwrap();
    let new_ids: Vec<String> = second[5..].iter().map(|r| r.id.clone()).collect();
    assert_eq!(out.created, Some(new_ids));
    assert_eq!(col.count(&Expr::All).await.unwrap(), 35);
    assert_eq!(col.get(&ids[..5], Fields::ALL).await.unwrap(), changed);

    // Deletes return the ids that existed, in the order given.
    let ask = vec![
        "missing-1".to_string(),
        ids[7].clone(),
        ids[6].clone(),
        "missing-2".into(),
        ids[8].clone(),
    ];
    let deleted = col.delete(&ask).await.unwrap();
    assert_eq!(
        deleted,
        vec![ids[7].clone(), ids[6].clone(), ids[8].clone()]
    );
    assert!(col.get(&ask, Fields::ID_ONLY).await.unwrap().is_empty());
    assert_eq!(col.count(&Expr::All).await.unwrap(), 32);
    assert!(col.delete(&ask).await.unwrap().is_empty());

    let vid1 = Expr::eq(Field::scalar("video_id"), "vid-1");
    let before = col.count(&vid1).await.unwrap();
    let removed = col.delete_where(&vid1).await.unwrap();
    assert_eq!(removed.len() as u64, before);
    assert!(before > 0);
    assert_eq!(col.count(&vid1).await.unwrap(), 0);
    assert_eq!(col.count(&Expr::All).await.unwrap(), 32 - before);

    // Invalid batches are refused before anything is written.
    let mut dup = rows("d", 2, 13);
    dup[1].id = dup[0].id.clone();
    let e = col.upsert(&dup, |_, _| {}).await.unwrap_err();
    assert_eq!(e.kind(), ErrorKind::Invalid, "{e}");
    let mut bad = rows("bad", 3, 14);
    bad[2].embedding.pop();
    let e = col.upsert(&bad, |_, _| {}).await.unwrap_err();
    assert_eq!(e.kind(), ErrorKind::Invalid, "{e}");
    assert!(col
        .get(&[bad[0].id.clone()], Fields::ID_ONLY)
        .await
        .unwrap()
        .is_empty());
    c.drop_collection(col.name()).await.unwrap();
}

#[tokio::test]
async fn scroll_returns_every_row_exactly_once() {
    let Some(url) = server_url("scroll_returns_every_row_exactly_once") else {
        return;
    };
    let c = client(&url).await;
    let col = fresh(&c, "scroll", &spec()).await;
    let all = rows("s", 250, 21);
    // Three segments: two sealed, one growing.
    for part in all.chunks(100) {
        col.upsert(part, |_, _| {}).await.unwrap();
        col.flush().await.unwrap();
    }
    for (filter, page) in [
        (Expr::All, 37),
        (Expr::HasAll(vec![0]), 9),
        (Expr::All, 250),
    ] {
        let mut seen: HashMap<String, usize> = HashMap::new();
        let mut after: Option<String> = None;
        let mut pages = 0;
        loop {
            let p = col
                .scroll(&filter, Fields::HIT, page, after.as_deref())
                .await
                .unwrap();
            pages += 1;
            assert!(p.rows.len() <= page);
            for r in &p.rows {
                *seen.entry(r.id.clone()).or_default() += 1;
            }
            match p.next {
                Some(n) => after = Some(n),
                None => break,
            }
            assert!(pages < 1000, "scroll does not end");
        }
        assert!(seen.values().all(|&n| n == 1), "a row came back twice");
        let got: BTreeSet<String> = seen.into_keys().collect();
        assert_eq!(
            got,
            expected(&all, &filter),
            "scroll with {filter:?}, page {page}"
        );
    }
    c.drop_collection(col.name()).await.unwrap();
}

#[tokio::test]
async fn alias_switches_atomically_between_collections() {
    let Some(url) = server_url("alias_switches_atomically_between_collections") else {
        return;
    };
    let c = client(&url).await;
    let blue = fresh(&c, "blue", &spec()).await;
    let green = fresh(&c, "green", &spec()).await;
    blue.upsert(&rows("b", 10, 31), |_, _| {}).await.unwrap();
    green.upsert(&rows("g", 12, 32), |_, _| {}).await.unwrap();
    let alias = format!("t_fleet_{}", std::process::id());
    let _ = c.drop_alias(&alias).await;

    c.point_alias(&alias, blue.name()).await.unwrap();
    let via = c.open(&alias).await.unwrap();
    assert_eq!(via.spec().dim, common::DIM);
    assert_eq!(c.describe(&alias).await.unwrap().name, blue.name());
    let q = rows("x", 1, 33).remove(0).embedding;
    let hits = via
        .search(std::slice::from_ref(&q), &SearchParams::top(20))
        .await
        .unwrap();
    assert_eq!(hits[0].len(), 10);
    assert!(hits[0].iter().all(|h| h.id.starts_with('b')));

    c.point_alias(&alias, green.name()).await.unwrap();
    let hits = via.search(&[q], &SearchParams::top(20)).await.unwrap();
    assert_eq!(hits[0].len(), 12);
    assert!(hits[0].iter().all(|h| h.id.starts_with('g')));
    assert_eq!(via.count(&Expr::All).await.unwrap(), 12);
    assert!(c
        .describe(green.name())
        .await
        .unwrap()
        .aliases
        .contains(&alias));
    assert!(!c
        .describe(blue.name())
        .await
        .unwrap()
        .aliases
        .contains(&alias));
    // Writes through the alias land in the collection it points at.
    via.upsert(&rows("w", 2, 34), |_, _| {}).await.unwrap();
    assert_eq!(green.count(&Expr::All).await.unwrap(), 14);
    assert_eq!(blue.count(&Expr::All).await.unwrap(), 10);

    c.drop_alias(&alias).await.unwrap();
    assert!(!c.exists(&alias).await.unwrap());
    c.drop_collection(blue.name()).await.unwrap();
    c.drop_collection(green.name()).await.unwrap();
}

#[tokio::test]
async fn acknowledged_writes_are_visible_to_the_next_read() {
    let Some(url) = server_url("acknowledged_writes_are_visible_to_the_next_read") else {
        return;
    };
    for level in [Consistency::Strong, Consistency::Session] {
        let cfg = ClientConfig {
            consistency: level,
            ..ClientConfig::default()
        };
        let c = MilvusClient::connect(&url, cfg).await.unwrap();
        let col = fresh(&c, &format!("visible_{level:?}").to_lowercase(), &spec()).await;
        col.upsert(&rows("base", 20, 41), |_, _| {}).await.unwrap();
        for (i, row) in rows("new", 5, 42).into_iter().enumerate() {
            col.upsert(std::slice::from_ref(&row), |_, _| {})
                .await
                .unwrap();
            // Right after the acknowledgement: by id, by search and in counts.
            let got = col
                .get(std::slice::from_ref(&row.id), Fields::ID_ONLY)
                .await
                .unwrap();
            assert_eq!(got.len(), 1, "{level:?}: get missed write {i}");
            let p = SearchParams {
                filter: Expr::eq(Field::Id, row.id.as_str()),
                ..SearchParams::top(1)
            };
            let hits = col
                .search(std::slice::from_ref(&row.embedding), &p)
                .await
                .unwrap();
            assert_eq!(hits[0].len(), 1, "{level:?}: search missed write {i}");
            assert_eq!(col.count(&Expr::All).await.unwrap(), 21 + i as u64);
            // And deletes: gone for the next read.
            if i % 2 == 0 {
                col.delete(std::slice::from_ref(&row.id)).await.unwrap();
                let after = col
                    .get(std::slice::from_ref(&row.id), Fields::ID_ONLY)
                    .await
                    .unwrap();
                assert!(after.is_empty(), "{level:?}: get saw deleted row {i}");
                col.upsert(std::slice::from_ref(&row), |_, _| {})
                    .await
                    .unwrap();
            }
        }
        c.drop_collection(col.name()).await.unwrap();
    }
}

#[tokio::test]
async fn failed_batch_is_rolled_back_or_reported_in_doubt() {
    let Some(url) = server_url("failed_batch_is_rolled_back_or_reported_in_doubt") else {
        return;
    };
    for atomic in [true, false] {
        let cfg = ClientConfig {
            atomic_batches: atomic,
            // One row per request, so the batch fails part-way.
            max_request_bytes: 1,
            ..ClientConfig::default()
        };
        let c = MilvusClient::connect(&url, cfg).await.unwrap();
        let mut server_spec = spec();
        server_spec.text_max_len = 40;
        let col = fresh(&c, &format!("abort_{atomic}"), &server_spec).await;
        let old = rows("a", 6, 51);
        col.upsert(&old, |_, _| {}).await.unwrap();
        // A handle that believes texts may be longer: the server refuses the last row only.
        let mut loose = server_spec.clone();
        loose.text_max_len = 1000;
        let handle = c.collection(col.name(), loose);
        let mut batch: Vec<Row> = old[..3].to_vec();
        for r in &mut batch {
            r.payload = json!({"overwritten": true});
        }
        batch.extend(rows("new", 3, 52));
        batch[5].text = Some("t".repeat(200));
        let err = handle.upsert(&batch, |_, _| {}).await.unwrap_err();
        let all_ids: Vec<String> = old.iter().chain(&batch).map(|r| r.id.clone()).collect();
        let now = col.get(&all_ids, Fields::ALL).await.unwrap();
        if atomic {
            assert!(matches!(err, MilvusError::BatchRolledBack { .. }), "{err}");
            assert_eq!(err.kind(), ErrorKind::Server, "{err}");
            // Exactly the rows from before the batch, unchanged.
            assert_eq!(now, old, "rollback restores the previous state");
        } else {
            let MilvusError::BatchInDoubt { ids, .. } = &err else {
                panic!("{err}")
            };
            assert_eq!(err.kind(), ErrorKind::InDoubt);
            let batch_ids: Vec<String> = batch.iter().map(|r| r.id.clone()).collect();
            assert_eq!(ids, &batch_ids);
            // Retrying the same batch (fixed) is safe and completes it.
            batch[5].text = Some("short".into());
            handle.upsert(&batch, |_, _| {}).await.unwrap();
            assert_eq!(col.count(&Expr::All).await.unwrap(), 9);
            assert_eq!(
                col.get(&[batch[0].id.clone()], Fields::ALL).await.unwrap()[0],
                batch[0]
            );
        }
        c.drop_collection(col.name()).await.unwrap();
    }
}

#[tokio::test]
async fn admin_spec_round_trip_index_rebuild_and_not_found() {
    let Some(url) = server_url("admin_spec_round_trip_index_rebuild_and_not_found") else {
        return;
    };
    let c = MilvusClient::connect(&url, ClientConfig::default())
        .await
        .unwrap();
    let s = spec().shards(2);
    let col = fresh(&c, "admin", &s).await;
    let info = c.describe(col.name()).await.unwrap();
    assert_eq!(info.spec, s);
    assert!(c
        .list_collections()
        .await
        .unwrap()
        .contains(&col.name().to_string()));
    // Ensure is idempotent; another schema under the same name is refused.
    c.ensure_collection(col.name(), &s).await.unwrap();
    let other = CollectionSpec::new(common::DIM + 1, common::PREDICATES);
    let e = c
        .ensure_collection(col.name(), &other)
        .await
        .err()
        .expect("mismatch");
    assert!(matches!(e, MilvusError::SchemaMismatch { .. }), "{e}");
    assert!(c.create_collection(col.name(), &s).await.is_err());

    let all = rows("i", 120, 61);
    col.upsert(&all, |_, _| {}).await.unwrap();
    let p = HnswParams {
        m: 8,
        ef_construction: 64,
    };
    let progress = col.build_index(Some(p)).await.unwrap();
    assert!(progress.finished);
    assert_eq!(progress.indexed_rows, 120);
    assert_eq!(c.describe(col.name()).await.unwrap().spec.index, p);
    let hits = col
        .search(&[all[77].embedding.clone()], &SearchParams::top(3))
        .await
        .unwrap();
    assert_eq!(hits[0][0].id, all[77].id);

    let missing = format!("t_missing_{}", std::process::id());
    let e = c.open(&missing).await.err().expect("missing collection");
    assert_eq!(e.kind(), ErrorKind::NotFound, "{e}");
    let e = c
        .collection(&missing, s.clone())
        .search(&[all[0].embedding.clone()], &SearchParams::top(1))
        .await;
    assert_eq!(e.unwrap_err().kind(), ErrorKind::NotFound);
    assert!(!c.drop_collection(&missing).await.unwrap());

    // A call that cannot finish in its deadline is a typed timeout.
    let hasty = MilvusClient::connect(&url, ClientConfig::default())
        .await
        .unwrap();
    let cfg = ClientConfig {
        timeout: Duration::from_micros(1),
        retries: 0,
        ..ClientConfig::default()
    };
    let hasty = MilvusClient::connect_lazy(hasty.url(), cfg).unwrap();
    let e = hasty
        .collection(col.name(), s)
        .count(&Expr::All)
        .await
        .unwrap_err();
    assert_eq!(e.kind(), ErrorKind::Timeout, "{e}");
    c.drop_collection(col.name()).await.unwrap();
}

// ---- no server needed: what a caller sees when Milvus is down, silent or misaddressed

#[tokio::test]
async fn closed_port_is_a_fast_unavailable_error() {
    let port = {
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().port()
    };
    let url = format!("http://127.0.0.1:{port}");
    let cfg = ClientConfig {
        timeout: Duration::from_secs(20),
        retries: 2,
        backoff: Duration::from_millis(50),
        ..ClientConfig::default()
    };
    let started = Instant::now();
    let e = MilvusClient::connect(&url, cfg.clone())
        .await
        .err()
        .expect("nothing listens");
    assert_eq!(e.kind(), ErrorKind::Unavailable, "{e}");
    assert_eq!(e.kind().http_status(), 503);
    assert!(
        e.to_string().contains(&url),
        "the error names the backend: {e}"
    );
    // Refused connections do not wait for the deadline (20 s): the retries give up first.
    assert!(
        started.elapsed() < cfg.timeout,
        "took {:?}",
        started.elapsed()
    );

    let lazy = MilvusClient::connect_lazy(&url, cfg).unwrap();
    let col = lazy.collection("fleet", spec());
    let e = col
        .search(&[vec![0.0; common::DIM]], &SearchParams::top(1))
        .await
        .unwrap_err();
    assert_eq!(e.kind(), ErrorKind::Unavailable, "{e}");
    let e = col.upsert(&rows("z", 2, 1), |_, _| {}).await.unwrap_err();
    assert_eq!(e.kind(), ErrorKind::Unavailable, "{e}");
}

#[tokio::test]
async fn silent_server_hits_the_deadline() {
    // Accepts connections and never answers.
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}", listener.local_addr().unwrap());
    std::thread::spawn(move || {
        let mut held = vec![];
        for s in listener.incoming().flatten() {
            held.push(s);
        }
    });
    let deadline = Duration::from_millis(800);
    let cfg = ClientConfig {
        timeout: deadline,
        ..ClientConfig::default()
    };
    let started = Instant::now();
    let e = MilvusClient::connect(&url, cfg)
        .await
        .err()
        .expect("no answer");
    assert_eq!(e.kind(), ErrorKind::Timeout, "{e}");
    assert_eq!(e.kind().http_status(), 504);
    assert!(started.elapsed() >= deadline);
    assert!(
        started.elapsed() < deadline * 5,
        "took {:?}",
        started.elapsed()
    );
}

#[tokio::test]
async fn malformed_url_is_invalid() {
    let e = MilvusClient::connect_lazy("not a url", ClientConfig::default())
        .err()
        .expect("bad url");
    assert_eq!(e.kind(), ErrorKind::Invalid);
}
