fn main() {
    println!("volpaint: CLI to be written");
}
