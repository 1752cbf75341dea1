//! Checks both binaries' tests run on their command lines: every argument says what it is,
//! and every subcommand's `--help` ends with an example that parses.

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

/// The problems with the `Example:` lines of `cli`'s subcommands: a subcommand without one,
/// or an example the command line does not accept (a shell redirection `> FILE` at its end is
/// left out).
pub fn example_problems(cli: &clap::Command) -> Vec<String> {
    let mut problems = Vec::new();
    for command in cli.get_subcommands() {
        let name = command.get_name();
        let example = command
            .get_after_help()
            .map(|h| h.to_string())
            .and_then(|h| {
                h.split_once("Example:\n")
                    .map(|(_, e)| e.trim().to_string())
            });
        let Some(example) = example else {
            problems.push(format!("{name}: no example"));
            continue;
        };
        let words: Vec<&str> = example
            .split_whitespace()
            .take_while(|w| !w.starts_with('>'))
            .collect();
        if let Err(e) = cli.clone().try_get_matches_from(&words) {
            problems.push(format!("{name}: `{example}` does not parse: {e}"));
        }
    }
    problems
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

    #[test]
    fn a_missing_or_wrong_example_is_named() {
        let cli = Command::new("tool")
            .subcommand(
                Command::new("run")
                    .arg(Arg::new("model").long("model"))
                    .after_help("Example:\n  tool run --model m > out.txt"),
            )
            .subcommand(
                Command::new("eval")
                    .arg(Arg::new("model").long("model"))
                    .after_help("Example:\n  tool eval --modle m"),
            )
            .subcommand(Command::new("info"));
        let problems = super::example_problems(&cli);
        assert_eq!(problems.len(), 2, "{problems:?}");
        assert!(problems[0].starts_with("eval: `tool eval --modle m` does not parse"));
        assert_eq!(problems[1], "info: no example");
    }
}
