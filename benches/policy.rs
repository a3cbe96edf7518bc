fn main() {
    panic!("benches/policy.rs: benchmark not implemented yet");
}
