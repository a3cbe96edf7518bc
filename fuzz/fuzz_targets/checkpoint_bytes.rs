#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| ac3mpc_fuzz::checkpoint_bytes(data));
