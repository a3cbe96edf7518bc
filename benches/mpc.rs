fn main() {
    panic!("benches/mpc.rs: benchmark not implemented yet");
}
