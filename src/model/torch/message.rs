//! libtorch's error texts: one line, without the C++ backtrace, and the
//! [`ModelError::Torch`] a failed tch call becomes.

use crate::model::ModelError;

pub(super) fn torch_err(e: tch::TchError) -> ModelError {
    ModelError::Torch(libtorch_message(&e.to_string()))
}

/// libtorch's error text as one line: its own message without the C++ backtrace it
/// appends ("Exception raised from … frame #0 …", whatever RUST_BACKTRACE says) and, for a
/// TorchScript failure, the error the interpreter re-raised rather than its traceback.
pub(crate) fn libtorch_message(text: &str) -> String {
    let mut t = text;
    for cut in ["Exception raised from", "\nframe #"] {
        if let Some(i) = t.find(cut) {
            t = &t[..i];
        }
    }
    if t.contains("Traceback of TorchScript") {
        if let Some(i) = t.rfind("RuntimeError: ") {
            t = &t[i + "RuntimeError: ".len()..];
        }
    }
    let t = t.trim().trim_start_matches("Internal torch error:").trim();
    let mut line = t.split_whitespace().collect::<Vec<_>>().join(" ");
    if line.chars().count() > 400 {
        line = line.chars().take(400).collect::<String>() + "…";
    }
    if line.is_empty() {
        "libtorch gave no message".into()
    } else {
        line
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// libtorch's texts, as tch returns them: one line, no C++ frames, the re-raised error
    /// of a TorchScript failure.
    #[test]
    fn libtorch_messages_become_one_line() {
        let load = "Internal torch error:\n PytorchStreamReader failed reading zip archive: failed finding central directory\n\
                    Exception raised from valid at /pytorch/caffe2/serialize/inline_container.cc:236 (most recent call first):\n\
                    frame #0: c10::Error::Error(c10::SourceLocation, std::string) + 0x98 (0x7f in libc10.so)\n\
                    frame #1: c10::detail::torchCheckFail(char const*, char const*, unsigned int, std::string const&) + 0x6a";
        assert_eq!(
            libtorch_message(load),
            "PytorchStreamReader failed reading zip archive: failed finding central directory"
        );
        let script = "The following operation failed in the TorchScript interpreter.\nTraceback of TorchScript, serialized code (most recent call last):\n  \
                      File \"code/__torch__/export.py\", line 40, in next_token_visible\n    _0 = torch.cat([k, k1], -2)\n         ~~~~~~~~~ <--- HERE\n\
                      RuntimeError: Sizes of tensors must match except in dimension 2. Expected size 2 but got size 1 for tensor number 1 in the list.\n";
        assert_eq!(
            libtorch_message(script),
            "Sizes of tensors must match except in dimension 2. Expected size 2 but got size 1 for tensor number 1 in the list."
        );
        assert_eq!(libtorch_message("  \n"), "libtorch gave no message");
        assert!(libtorch_message(&"x".repeat(5000)).chars().count() <= 401);
    }
}
