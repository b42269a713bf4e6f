//! `dfuav-stack`: the supervisor and the user's command line.

fn main() -> std::process::ExitCode {
    supervisor::cli::main()
}
