mod common;
use safeauto_milvus::*;

#[tokio::test]
async fn smoke() {
    let Some(url) = common::server_url("smoke") else { return };
    let c = common::client(&url).await;
    println!("version {}", c.server_version().await.unwrap());
    let col = common::fresh(&c, "smoke", &common::spec()).await;
    let rows = common::rows("r", 20, 1);
    let out = col.upsert(&rows, |_, _| {}).await.unwrap();
    println!("{out:?}");
    let got = col.get(&[rows[3].id.clone(), "nope".into(), rows[0].id.clone()], Fields::ALL).await.unwrap();
    assert_eq!(got, vec![rows[3].clone(), rows[0].clone()]);
    let hits = col.search(&[rows[5].embedding.clone()], &SearchParams::top(3)).await.unwrap();
    println!("{hits:?}");
    println!("count {}", col.count(&Expr::All).await.unwrap());
    let info = c.describe(col.name()).await.unwrap();
    println!("{info:?}");
    c.drop_collection(col.name()).await.unwrap();
}
