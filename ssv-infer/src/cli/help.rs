//! A check both binaries' tests run on their command lines: every argument says what it is.

/// `SUBCOMMAND --ARG` for every argument of `cli` and of its subcommands that has no help text
/// (clap's own `--help` and `--version` aside).
pub fn arguments_without_help(cli: &clap::Command) -> Vec<String> {
    let mut missing = Vec::new();
    for command in std::iter::once(cli).chain(cli.get_subcommands()) {
        for arg in command.get_arguments() {
            let builtin = matches!(arg.get_id().as_str(), "help" | "version");
            if !builtin && arg.get_help().is_none() {
                missing.push(format!("{} --{}", command.get_name(), arg.get_id()));
            }
        }
    }
    missing
}

#[cfg(test)]
mod tests {
    use clap::{Arg, Command};

    #[test]
    fn an_argument_without_help_is_named() {
        let cli = Command::new("tool")
            .arg(Arg::new("threads").long("threads").help("Threads"))
            .subcommand(
                Command::new("run")
                    .arg(Arg::new("model").long("model").help("The model"))
                    .arg(Arg::new("seed").long("seed")),
            );
        assert_eq!(super::arguments_without_help(&cli), ["run --seed"]);
    }
}
