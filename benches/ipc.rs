fn main() {
    panic!("benches/ipc.rs: benchmark not implemented yet");
}
