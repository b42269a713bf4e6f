//! `dfuav-node`: one process of the stack, started by `dfuav-stack run` (`dfuav_stack::role`).

fn main() -> std::process::ExitCode {
    dfuav_stack::role::main()
}
