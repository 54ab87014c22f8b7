#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| safeauto_fuzz::harness::query_parse(data));
