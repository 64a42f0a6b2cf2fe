//! The named colours (the words a prompt uses) and their nominal sRGB values: seen,
//! unseen (only in `unseen-colour`) and the neutral distractor colours.

/// A named colour and its nominal sRGB value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Colour {
    pub name: &'static str,
    pub rgb: [u8; 3],
}

const fn c(name: &'static str, r: u8, g: u8, b: u8) -> Colour {
    Colour { name, rgb: [r, g, b] }
}

/// Colours of graspable objects in every split but `unseen-colour`.
pub const SEEN_COLOURS: [Colour; 8] = [
    c("red", 200, 30, 35),
    c("green", 40, 150, 60),
    c("blue", 30, 70, 190),
    c("yellow", 230, 200, 40),
    c("orange", 240, 120, 20),
    c("purple", 120, 50, 150),
    c("white", 235, 235, 228),
    c("black", 32, 32, 34),
];
/// Only in `unseen-colour`.
pub const UNSEEN_COLOURS: [Colour; 4] =
    [c("pink", 245, 140, 185), c("cyan", 40, 200, 215), c("brown", 125, 78, 40), c("lime", 165, 225, 45)];
/// Distractors are neutral in every split, so a split varies only what it names.
pub const DISTRACTOR_COLOURS: [Colour; 4] =
    [c("grey", 122, 122, 120), c("beige", 205, 190, 155), c("slate", 78, 88, 100), c("tan", 172, 142, 102)];

pub fn colour_by_name(name: &str) -> Option<Colour> {
    SEEN_COLOURS.iter().chain(&UNSEEN_COLOURS).chain(&DISTRACTOR_COLOURS).find(|c| c.name == name).copied()
}
