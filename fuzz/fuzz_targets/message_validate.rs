#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| ac3mpc_fuzz::message_validate(data));
