//! Operator commands: text, push-to-talk button, voice.
