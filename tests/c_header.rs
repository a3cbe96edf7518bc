//! `clients/c/ac3mpc.h` against the Rust definitions: compiles `clients/c/print_layout.c` with
//! the system C compiler (`cc`, or `$CC`) in strict C11, runs it, and compares every size,
//! alignment, offset, field size, type name, constant and service name it prints with
//! `size_of` / `align_of` / `offset_of!` and the constants of `ac3mpc::ipc`. The header's own
//! `_Static_assert`s fail the compilation on a wrong offset; this test also catches a field or
//! constant that is missing, renamed or reordered on either side.

#[allow(dead_code)]
mod wire_layouts;

use std::path::Path;
use std::process::Command as Process;

/// Compiles and runs `clients/c/print_layout.c`.
fn print_layout() -> String {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = tempfile::tempdir().unwrap();
    let exe = dir.path().join("print_layout");
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".to_string());
    let out = Process::new(&cc)
        .args(["-std=c11", "-Wall", "-Wextra", "-pedantic", "-Werror", "-I"])
        .arg(root.join("clients/c"))
        .arg(root.join("clients/c/print_layout.c"))
        .arg("-o")
        .arg(&exe)
        .output()
        .unwrap_or_else(|e| {
            panic!("cannot run the C compiler `{cc}` (install gcc or set CC): {e}")
        });
    assert!(
        out.status.success(),
        "{cc} failed on clients/c/print_layout.c:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let run = Process::new(&exe).output().unwrap();
    assert!(run.status.success(), "print_layout failed: {run:?}");
    String::from_utf8(run.stdout).unwrap()
}

#[test]
fn c_header_layouts_match_the_rust_messages() {
    let printed = wire_layouts::parse(&print_layout());
    wire_layouts::assert_matches_rust("C", &printed);
}

#[test]
fn c_header_compiles_as_cplusplus() {
    // C++ clients include the same header; its static asserts use the C++ spelling there.
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let cxx = std::env::var("CXX").unwrap_or_else(|_| "c++".to_string());
    let out = Process::new(&cxx)
        .args(["-std=c++11", "-Wall", "-Wextra", "-pedantic", "-Werror"])
        .args(["-x", "c++", "-fsyntax-only"])
        .arg(root.join("clients/c/ac3mpc.h"))
        .output()
        .unwrap_or_else(|e| {
            panic!("cannot run the C++ compiler `{cxx}` (install g++ or set CXX): {e}")
        });
    assert!(
        out.status.success(),
        "{cxx} failed on clients/c/ac3mpc.h:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
}
