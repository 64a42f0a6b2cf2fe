//! Logging to stderr in a form journald understands: under systemd
//! (`$JOURNAL_STREAM` set) each line starts with an sd-daemon `<N>` priority so
//! the journal keeps levels; on a terminal, coloured levels; elsewhere plain.
//! `RUST_LOG` filters as usual (default `info`).

use std::io::Write;

pub fn init() {
    let journald = std::env::var_os("JOURNAL_STREAM").is_some();
    let mut b = env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("info"));
    if journald {
        b.write_style(env_logger::WriteStyle::Never);
        b.format(|buf, r| {
            let prio = match r.level() {
                log::Level::Error => 3,
                log::Level::Warn => 4,
                log::Level::Info => 6,
                log::Level::Debug | log::Level::Trace => 7,
            };
            writeln!(buf, "<{prio}>{}: {}", r.target(), r.args())
        });
    } else {
        b.format_timestamp_millis();
    }
    // A second init (tests) is harmless.
    let _ = b.try_init();
}
