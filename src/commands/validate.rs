//! `satd validate`: load and check a configuration file, print what it resolves to, exit 0 or 2.

use super::{load_config, Failure, Globals};

pub fn run(globals: &Globals) -> Result<(), Failure> {
    let config = load_config(globals)?;
    println!("{}: ok", config.origin);
    println!("  state_dir      {}", config.paths.state_dir.display());
    println!("  output_dir     {}", config.paths.output_dir.display());
    println!("  quarantine_dir {}", config.paths.quarantine_dir.display());
    for d in &config.drops {
        println!("  drop           {} ({:?})", d.path.display(), d.mode);
    }
    Ok(())
}
