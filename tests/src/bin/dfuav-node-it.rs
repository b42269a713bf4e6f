//! `dfuav-node` built inside this test package: the supervisor of `dfuav-stack-it` starts the
//! stack's processes from it (`dfuav_stack::role::process_exe`).

fn main() -> std::process::ExitCode {
    dfuav_stack::role::main()
}
