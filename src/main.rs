// Ingest allocates and frees thousands of vectors per request on several threads; glibc's
// allocator made JSON ingest 1.2-1.6x slower at 100k rows (`bench ingest`), and training is as
// fast as with glibc tuned to keep freed memory mapped.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> std::process::ExitCode {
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
