//! Prometheus metrics: request counts and latencies by route, plus per-collection gauges read at
//! scrape time.

use prometheus_client::encoding::text::encode;
use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{exponential_buckets, Histogram};
use prometheus_client::registry::Registry;

use safeauto_collection::Service;

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct RequestLabels {
    pub method: String,
    pub route: String,
    pub status: u16,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct RouteLabels {
    pub method: String,
    pub route: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct CollectionLabels {
    pub collection: String,
}

fn latency_histogram() -> Histogram {
    // 50 us .. ~13 s
    Histogram::new(exponential_buckets(0.00005, 2.0, 19))
}

pub struct Metrics {
    registry: Registry,
    pub requests: Family<RequestLabels, Counter>,
    pub latency: Family<RouteLabels, Histogram, fn() -> Histogram>,
    pub ingested: Family<CollectionLabels, Counter>,
    experiences: Family<CollectionLabels, Gauge>,
    segments: Family<CollectionLabels, Gauge>,
    wal_bytes: Family<CollectionLabels, Gauge>,
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

impl Metrics {
    pub fn new() -> Metrics {
        let mut registry = Registry::with_prefix("safeauto");
        let requests = Family::<RequestLabels, Counter>::default();
        let latency = Family::<RouteLabels, Histogram, fn() -> Histogram>::new_with_constructor(
            latency_histogram as fn() -> Histogram,
        );
        let ingested = Family::<CollectionLabels, Counter>::default();
        let experiences = Family::<CollectionLabels, Gauge>::default();
        let segments = Family::<CollectionLabels, Gauge>::default();
        let wal_bytes = Family::<CollectionLabels, Gauge>::default();
        registry.register(
            "http_requests",
            "HTTP requests by route and status",
            requests.clone(),
        );
        registry.register(
            "http_request_duration_seconds",
            "HTTP request latency by route",
            latency.clone(),
        );
        registry.register(
            "ingested_experiences",
            "Experiences accepted by ingest",
            ingested.clone(),
        );
        registry.register(
            "collection_experiences",
            "Live experiences per collection",
            experiences.clone(),
        );
        registry.register(
            "collection_segments",
            "Immutable segments per collection",
            segments.clone(),
        );
        registry.register(
            "collection_wal_bytes",
            "Bytes in the write-ahead log since the last compaction",
            wal_bytes.clone(),
        );
        Metrics {
            registry,
            requests,
            latency,
            ingested,
            experiences,
            segments,
            wal_bytes,
        }
    }

    /// The Prometheus text exposition, with collection gauges refreshed from `svc`.
    pub fn render(&self, svc: &Service) -> String {
        for name in svc.names() {
            // Only a backend that keeps its experiences in this process has these counters.
            if let Some(st) = svc.backend(&name).ok().and_then(|c| c.store_stats()) {
                let l = CollectionLabels { collection: name };
                self.experiences
                    .get_or_create(&l)
                    .set(st.experiences as i64);
                self.segments.get_or_create(&l).set(st.segments as i64);
                self.wal_bytes.get_or_create(&l).set(st.wal_bytes as i64);
            }
        }
        let mut out = String::new();
        if encode(&mut out, &self.registry).is_err() {
            out.push_str("# metrics encoding failed\n");
        }
        out
    }
}
