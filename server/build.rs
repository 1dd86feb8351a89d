//! Generates the gRPC code from `proto/` (one place for protos, as Qdrant does) and the
//! descriptor set that server reflection serves.
fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protoc = protoc_bin_vendored::protoc_bin_path()?;
    std::env::set_var("PROTOC", protoc);
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../proto");
    let files = [
        root.join("gordon/v1/reward.proto"),
        root.join("gordon/v1/admin.proto"),
    ];
    for f in &files {
        println!("cargo:rerun-if-changed={}", f.display());
    }
    tonic_prost_build::configure()
        .codec_path("crate::service::codec::StrictProstCodec")
        // Hand-written, wire-identical FrameResult whose version/hash are shared `Bytes`
        // (a refcount per result instead of two string allocations).
        .extern_path(".gordon.v1.FrameResult", "crate::frame_result::FrameResult")
        .file_descriptor_set_path(out.join("gordon_descriptor.bin"))
        .compile_protos(&files, &[root])?;
    Ok(())
}
