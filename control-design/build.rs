//! With the `lmi` feature, links the BLAS and LAPACK that clarabel's PSD cone calls: the
//! system's OpenBLAS, which carries both (Debian: libopenblas-dev).

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    if std::env::var_os("CARGO_FEATURE_LMI").is_some() {
        println!("cargo:rustc-link-lib=dylib=openblas");
    }
}
