fn main() {
    panic!("benches/plant.rs: benchmark not implemented yet");
}
