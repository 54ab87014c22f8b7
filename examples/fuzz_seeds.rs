//! Write the fuzz targets' starting inputs under `fuzz/seeds/<target>/` (run from the repository
//! root: `cargo run --release --example fuzz_seeds`), for `cargo fuzz run <target> fuzz/seeds/<target>`.

#[path = "../fuzz/src/harness.rs"]
#[allow(dead_code)]
mod harness;

fn main() -> std::io::Result<()> {
    let repo = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let seeds = harness::seeds(repo);
    for (target, name, bytes) in &seeds {
        let dir = repo.join("fuzz/seeds").join(target);
        std::fs::create_dir_all(&dir)?;
        std::fs::write(dir.join(name), bytes)?;
    }
    println!("{} seeds written under fuzz/seeds/", seeds.len());
    Ok(())
}
