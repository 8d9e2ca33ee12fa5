//! `facestream-test-pki DIR`: writes a test CA and the server and client certificates it
//! signed (for 127.0.0.1 and localhost) into DIR, as `ca.pem`, `server.pem`,
//! `server-key.pem`, `client.pem` and `client-key.pem`.

fn main() -> anyhow::Result<()> {
    let dir = std::env::args_os()
        .nth(1)
        .map(std::path::PathBuf::from)
        .ok_or_else(|| anyhow::anyhow!("usage: facestream-test-pki DIR"))?;
    std::fs::create_dir_all(&dir)?;
    facestream_tests::TestPki::generate(&dir, "")?;
    println!("{}", dir.display());
    Ok(())
}
