fn main() {
    eprintln!("rally: not implemented yet");
    std::process::exit(2);
}
