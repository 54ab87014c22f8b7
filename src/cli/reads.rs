//! `scroll` and `count`: the REST reads by filter, over a data directory.

use clap::Args;
use serde_json::{json, Value};

use super::{emit, CliError, DataDir, JsonFlag};
use crate::api::reads::{self, CountResponse, ScrollResponse};

/// `scroll --collection C [--filter JSON] [--limit N] [--offset ID]`.
#[derive(Args, Debug)]
#[command(
    after_help = "Example: safeauto-db scroll --data ./safeauto-data --collection bx --limit 100 --filter '{\"must\": [{\"predicate\": \"SolidRedLight\"}]}' --json"
)]
pub struct ScrollArgs {
    #[command(flatten)]
    pub data: DataDir,
    /// The collection (or alias).
    #[arg(long)]
    pub collection: String,
    /// A filter as `POST .../experiences/scroll` takes it (JSON).
    #[arg(long)]
    pub filter: Option<String>,
    /// Experiences on the page, 1..=10,000.
    #[arg(long, default_value_t = reads::DEFAULT_SCROLL_LIMIT)]
    pub limit: u64,
    /// Where the page starts: the `next_offset` of the previous page.
    #[arg(long)]
    pub offset: Option<String>,
    /// Include the modality vectors and the text embedding.
    #[arg(long)]
    pub with_vectors: bool,
    /// Leave out payloads and text.
    #[arg(long)]
    pub without_payload: bool,
    #[command(flatten)]
    pub json: JsonFlag,
}

/// `count --collection C [--filter JSON]`.
#[derive(Args, Debug)]
#[command(
    after_help = "Example: safeauto-db count --data ./safeauto-data --collection bx --filter '{\"must\": [{\"key\": \"payload.video_id\", \"match\": {\"value\": \"v1\"}}]}'"
)]
pub struct CountArgs {
    #[command(flatten)]
    pub data: DataDir,
    /// The collection (or alias).
    #[arg(long)]
    pub collection: String,
    /// A filter as `POST .../experiences/count` takes it (JSON); without it, every experience.
    #[arg(long)]
    pub filter: Option<String>,
    #[command(flatten)]
    pub json: JsonFlag,
}

/// The `--filter` text as JSON (checked in full by the body parser it is handed to).
fn filter_json(text: &Option<String>) -> Result<Option<Value>, CliError> {
    text.as_deref()
        .map(|t| {
            serde_json::from_str(t)
                .map_err(|e| CliError::Input(format!("--filter is not JSON: {e}")))
        })
        .transpose()
}

pub fn scroll(a: ScrollArgs) -> Result<(), CliError> {
    let svc = crate::data::open(&a.data.data)?;
    let coll = svc.collection(&a.collection)?;
    let mut body = json!({
        "limit": a.limit,
        "with_vectors": a.with_vectors,
        "with_payload": !a.without_payload,
    });
    if let Some(f) = filter_json(&a.filter)? {
        body["filter"] = f;
    }
    if let Some(o) = &a.offset {
        body["offset"] = json!(o);
    }
    let req = reads::parse_scroll(body.to_string().as_bytes(), coll.schema())?;
    let page = ScrollResponse::new(coll.scroll(&req), coll.schema(), req.projection);
    let v = serde_json::to_value(&page).map_err(|e| CliError::Other(e.to_string()))?;
    emit(a.json.json, &v, || {
        let mut lines: Vec<String> = page.experiences.iter().map(|e| e.id.clone()).collect();
        lines.push(match &page.next_offset {
            Some(o) => format!("next page: --offset {o}"),
            None => "end of the collection".into(),
        });
        lines.join("\n")
    });
    Ok(())
}

pub fn count(a: CountArgs) -> Result<(), CliError> {
    let svc = crate::data::open(&a.data.data)?;
    let coll = svc.collection(&a.collection)?;
    let mut body = json!({});
    if let Some(f) = filter_json(&a.filter)? {
        body["filter"] = f;
    }
    let f = reads::parse_count(body.to_string().as_bytes(), coll.schema())?;
    let r = CountResponse {
        count: coll.count_matching(&f),
    };
    let v = serde_json::to_value(&r).map_err(|e| CliError::Other(e.to_string()))?;
    emit(a.json.json, &v, || r.count.to_string());
    Ok(())
}
