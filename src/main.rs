fn main() -> std::process::ExitCode {
    // Before any thread starts: training in-process is 1.4x faster when freed buffers stay mapped.
    safeauto_embed::keep_freed_memory();
    let cli = safeauto_db::cli::parse();
    match safeauto_db::cli::run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            let mut src = std::error::Error::source(&e);
            while let Some(s) = src {
                eprintln!("  caused by: {s}");
                src = s.source();
            }
            std::process::ExitCode::FAILURE
        }
    }
}
