//! `graspd`: the command line an operator types, built without the model runtime.
//!
//! It links no libtorch (a libtorch binary spends a third of a second loading it before
//! `main`), so `graspd grasp stop` and `graspd arm stop` reach the wire in milliseconds. The
//! commands that load a model execute `graspd-model`, installed beside it (src/cli/mod.rs).

use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::ExitCode;

mod cli;

/// The model's commands: `graspd-model` beside this binary, run in this process's place
/// (same pid, arguments, environment and file descriptors: systemd's notify socket, watchdog
/// and credentials carry over to the daemon).
struct Exec;

/// `graspd-model` in this binary's folder (`/proc/self/exe` resolves symlinks).
fn model_binary() -> std::io::Result<PathBuf> {
    Ok(std::env::current_exe()?.with_file_name("graspd-model"))
}

impl cli::ModelCommands for Exec {
    fn run(&self, _cmd: cli::Cmd) -> ExitCode {
        let err = match model_binary() {
            Ok(bin) => {
                let mut args = std::env::args_os();
                let arg0 = args.next().unwrap_or_else(|| "graspd".into());
                // exec only returns on failure.
                let err = std::process::Command::new(&bin).arg0(arg0).args(args).exec();
                format!("{}: {err}", bin.display())
            }
            Err(e) => format!("finding this binary's folder: {e}"),
        };
        eprintln!(
            "graspd: this command loads a model, which graspd-model runs (the libtorch build, \
             installed beside graspd: `install target/release/graspd target/release/graspd-model \
             /usr/local/bin/`): {err}"
        );
        ExitCode::from(2)
    }
}

fn main() -> ExitCode {
    cli::main(&Exec)
}
