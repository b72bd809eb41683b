//! `backend` binary: a thin shell over the library (see `backend::cli`).
fn main() -> std::process::ExitCode {
    backend::cli::main()
}
