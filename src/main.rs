use clap::Parser;

fn main() {
    let cli = ddlmvs::cli::Cli::parse();
    if let Err(e) = ddlmvs::cli::run(cli) {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
