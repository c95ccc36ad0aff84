// The shared library's SONAME, libcsm_client.so.<major>.<minor> while the major version is 0 (as libcsm's): a
// release that changes the C ABI changes the minor version, so a program linked against one never loads another.
// Cargo gives a cdylib no SONAME of its own.
fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    if std::env::var("CARGO_CFG_TARGET_OS").as_deref() == Ok("linux") {
        let major = std::env::var("CARGO_PKG_VERSION_MAJOR").unwrap();
        let soversion = if major == "0" {
            format!("0.{}", std::env::var("CARGO_PKG_VERSION_MINOR").unwrap())
        } else {
            major
        };
        println!("cargo:rustc-cdylib-link-arg=-Wl,-soname,libcsm_client.so.{soversion}");
    }
}
