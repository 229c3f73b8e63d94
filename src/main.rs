//! The `drsc` binary: parses flags and hands over to the library's CLI.

use std::process::ExitCode;

fn main() -> ExitCode {
    drsc::threads::bound_openmp_spinning();
    drsc::cli::main()
}
