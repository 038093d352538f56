use clap::Parser;

fn main() {
    quiet_lavapipe();
    let cli = ddlmvs::cli::Cli::parse();
    if let Err(e) = ddlmvs::cli::run(cli) {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}

/// Mesa's lavapipe prints "error: XDG_RUNTIME_DIR is invalid" when the variable
/// is unset (containers, CI), which reads like an error of ours: point it at a
/// private temporary folder before any GPU work.
fn quiet_lavapipe() {
    if std::env::var_os("XDG_RUNTIME_DIR").is_none() {
        let dir = std::env::temp_dir().join(format!("ddlmvs-xdg-{}", std::process::id()));
        if std::fs::create_dir_all(&dir).is_ok() {
            #[cfg(unix)]
            {
                use std::os::unix::fs::PermissionsExt;
                let _ = std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o700));
            }
            // SAFETY: called first thing in main, before any other thread exists.
            unsafe { std::env::set_var("XDG_RUNTIME_DIR", &dir) };
        }
    }
}
