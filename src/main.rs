fn main() {
    println!("graspd {}", env!("CARGO_PKG_VERSION"));
}
