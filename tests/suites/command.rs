//! Integration tests: commands: the control socket, stop beating every other input, voice.
//!
//! One test binary per area (each links graspd, and with the default feature libtorch);
//! each module is one file in tests/, named as its tests are (`cargo test --test command command_socket::`).

#[path = "../command_socket.rs"]
mod command_socket;
#[path = "../command_stop_wins.rs"]
mod command_stop_wins;
#[path = "../command_voice.rs"]
mod command_voice;
