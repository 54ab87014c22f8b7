//! `bench snapshot`: how long a snapshot and its restore take, against copying the same files
//! with `cp -r`, archiving them with `tar` and reading them once, in the same run.

use std::path::Path;
use std::process::Command;
use std::time::Instant;

use clap::Args;
use serde_json::json;

use safeauto_storage::{Schema, ValidBatch};

use safeauto_datagen::experiences::{Synth, SynthConfig};

use crate::error::BenchError;
use crate::harness::Harness;
use crate::output::{emit, Progress};

#[derive(Args, Debug)]
#[command(after_help = "Example: safeauto-db bench snapshot --n 100000 --json")]
pub struct BenchSnapshotArgs {
    /// Synthetic experiences to ingest before the snapshot.
    #[arg(long, default_value_t = 100_000)]
    pub n: usize,
    /// Leave out the 1024-d video vectors.
    #[arg(long)]
    pub no_video: bool,
    /// Seed of the synthetic data.
    #[arg(long, default_value_t = 42)]
    pub seed: u64,
    /// Where the temporary database goes (default: the system's temporary directory).
    #[arg(long)]
    pub dir: Option<std::path::PathBuf>,
    /// Print the machine-readable report (JSON) instead of the human one.
    #[arg(long)]
    pub json: bool,
}

fn other(what: &str) -> impl FnOnce(std::io::Error) -> BenchError + '_ {
    move |e| BenchError::Other(format!("{what}: {e}"))
}

/// Seconds a shell command takes; `None` when the tool is missing or fails.
fn time_cmd(cmd: &mut Command) -> Option<f64> {
    let t0 = Instant::now();
    let ok = cmd.status().ok()?.success();
    ok.then(|| t0.elapsed().as_secs_f64())
}

/// Bytes of every file under `dir`, and the time to read them all once.
fn read_all(dir: &Path) -> Result<(u64, f64), BenchError> {
    let t0 = Instant::now();
    let mut bytes = 0u64;
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).map_err(|e| BenchError::io(&d, e))? {
            let p = e.map_err(|e| BenchError::io(&d, e))?.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let mut f = std::fs::File::open(&p).map_err(|e| BenchError::io(&p, e))?;
                bytes += std::io::copy(&mut f, &mut std::io::sink())
                    .map_err(|e| BenchError::io(&p, e))?;
            }
        }
    }
    Ok((bytes, t0.elapsed().as_secs_f64()))
}

fn load_average() -> Option<String> {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
}

fn ratio(a: f64, b: Option<f64>) -> Option<f64> {
    b.filter(|b| *b > 0.0).map(|b| a / b)
}

pub fn run(h: &dyn Harness, a: BenchSnapshotArgs) -> Result<(), BenchError> {
    let tmp = match &a.dir {
        Some(d) => tempfile::tempdir_in(d),
        None => tempfile::tempdir(),
    }
    .map_err(other("temporary directory"))?;
    let data = tmp.path().join("data");
    let svc = h.open(&data)?;
    let coll = svc.create("bench", Schema::builtin("bddx")?)?;
    let video = !a.no_video;
    let bar = Progress::new(a.n as u64, "ingest");
    let mut batch = Vec::with_capacity(2000);
    for row in Synth::new(SynthConfig {
        n: a.n,
        seed: a.seed,
        video,
        id_prefix: "s".into(),
    }) {
        batch.push(row.to_draft());
        if batch.len() == 2000 {
            bar.inc(batch.len() as u64);
            coll.upsert(ValidBatch::from_drafts(
                std::mem::take(&mut batch),
                coll.schema(),
            )?)?;
        }
    }
    bar.inc(batch.len() as u64);
    coll.upsert(ValidBatch::from_drafts(batch, coll.schema())?)?;
    bar.finish();
    let stats = coll.store().stats();
    let src = coll.store().dir().to_path_buf();
    drop(coll);

    let bar = Progress::new(6, "measure");
    // Peers first, so every step finds the files in the page cache alike.
    let (dir_bytes, read_s) = read_all(&src)?;
    bar.inc(1);
    let cp_dst = tmp.path().join("cp-copy");
    let cp_s = time_cmd(Command::new("cp").arg("-r").arg(&src).arg(&cp_dst));
    bar.inc(1);
    let tar_out = tmp.path().join("peer.tar");
    let tar_c_s = time_cmd(
        Command::new("tar")
            .arg("-cf")
            .arg(&tar_out)
            .arg("-C")
            .arg(&src)
            .arg("."),
    );
    bar.inc(1);

    bar.message("snapshot".into());
    let t0 = Instant::now();
    let info = svc.create_snapshot("bench")?;
    let create_s = t0.elapsed().as_secs_f64();
    bar.inc(1);
    let file = svc.snapshot_file("bench", &info.name)?;

    let tar_x_dst = tmp.path().join("peer-extract");
    std::fs::create_dir_all(&tar_x_dst).map_err(|e| BenchError::io(&tar_x_dst, e))?;
    let tar_x_s = time_cmd(
        Command::new("tar")
            .arg("-xf")
            .arg(&file)
            .arg("-C")
            .arg(&tar_x_dst),
    );
    bar.inc(1);

    bar.message("restore".into());
    let t0 = Instant::now();
    let tar = std::fs::File::open(&file).map_err(|e| BenchError::io(&file, e))?;
    let (restored, _) = svc.restore_snapshot(
        "restored",
        std::io::BufReader::with_capacity(1 << 20, tar),
        h.restore_limits(),
    )?;
    let restored = restored.store().read().len();
    let restore_s = t0.elapsed().as_secs_f64();
    bar.inc(1);
    bar.finish();
    if restored != stats.experiences {
        return Err(BenchError::Other(format!(
            "restored {restored} experiences of {}",
            stats.experiences
        )));
    }

    let report = json!({
        "n": a.n,
        "video": video,
        "experiences": stats.experiences,
        "segments": stats.segments,
        "wal_bytes": stats.wal_bytes,
        "collection_bytes": dir_bytes,
        "snapshot_bytes": info.size,
        "snapshot_lsn": info.lsn,
        "create_s": create_s,
        "restore_s": restore_s,
        "peers": {
            "read_once_s": read_s,
            "cp_r_s": cp_s,
            "tar_create_s": tar_c_s,
            "tar_extract_s": tar_x_s,
        },
        "ratios": {
            "create_vs_cp_r": ratio(create_s, cp_s),
            "create_vs_tar_create": ratio(create_s, tar_c_s),
            "create_vs_read_once": ratio(create_s, Some(read_s)),
            "restore_vs_cp_r": ratio(restore_s, cp_s),
            "restore_vs_tar_extract": ratio(restore_s, tar_x_s),
        },
        "create_mb_per_s": dir_bytes as f64 / 1e6 / create_s,
        "restore_mb_per_s": info.size as f64 / 1e6 / restore_s,
        "load_average": load_average(),
    });
    let fmt = |x: Option<f64>| x.map_or("n/a".to_string(), |v| format!("{v:.3}"));
    emit(a.json, &report, || {
        format!(
            "{} experiences ({}), {:.1} MB in {} segments + {:.1} MB log\n\
             snapshot create {create_s:.3} s ({:.2}x cp -r {} s, {:.2}x tar -c {} s, read once {read_s:.3} s)\n\
             restore        {restore_s:.3} s ({:.2}x cp -r, {:.2}x tar -x {} s; restore verifies and fsyncs)\n\
             load average {}",
            stats.experiences,
            if video { "with 1024-d video" } else { "no video" },
            dir_bytes as f64 / 1e6,
            stats.segments,
            stats.wal_bytes as f64 / 1e6,
            ratio(create_s, cp_s).unwrap_or(f64::NAN),
            fmt(cp_s),
            ratio(create_s, tar_c_s).unwrap_or(f64::NAN),
            fmt(tar_c_s),
            ratio(restore_s, cp_s).unwrap_or(f64::NAN),
            ratio(restore_s, tar_x_s).unwrap_or(f64::NAN),
            fmt(tar_x_s),
            load_average().unwrap_or_default(),
        )
    });
    Ok(())
}
