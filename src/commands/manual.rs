//! `drivemeta man`: the manual pages, one per command (`drivemeta(1)`, `drivemeta-run(1)`,
//! `drivemeta-model-add(1)`, ...), made from the same clap definitions as `--help`, each with
//! the exit codes and the pages it refers to.

use std::io::Write;
use std::path::{Path, PathBuf};

use clap::CommandFactory;
use roff::{Roff, bold, roman};

use super::{Cli, UsageError, exit};

/// The exit codes, as the README's table gives them (a test keeps the two the same).
pub const EXIT_CODES: &[(u8, &str)] = &[
    (exit::OK, "all done (frames waiting for data a source has not got yet are not failures)"),
    (exit::ERROR, "error (nothing half-written)"),
    (
        exit::PARTIAL,
        "done, but rows were rejected (ingest) or frames failed or a stage stopped with frames pending (run); \
         summary printed",
    ),
    (
        exit::USAGE,
        "a usage error (an unknown flag or value; a trip, stage or column that is not there; a stage named that is \
         not configured; an invalid `--where`): said in one line, nothing was done",
    ),
    (exit::INTERRUPTED, "interrupted (Ctrl-C or SIGTERM)"),
];

#[derive(Debug, clap::Args)]
pub struct ManArgs {
    /// The command whose page to print (`run`, `model add`); default: drivemeta(1).
    pub command: Vec<String>,

    /// Write every page (drivemeta.1, drivemeta-run.1, ...) into this folder instead.
    #[arg(long, value_name = "DIR", conflicts_with = "command")]
    pub out_dir: Option<PathBuf>,
}

/// The whole command tree, built (each subcommand knows its full name), and its pages in
/// order: the top first, then each command before its own subcommands.
fn pages() -> Vec<clap::Command> {
    fn walk(command: &clap::Command, pages: &mut Vec<clap::Command>) {
        pages.push(command.clone());
        for sub in command.get_subcommands().filter(|s| !s.is_hide_set()) {
            walk(sub, pages);
        }
    }
    let mut top = Cli::command().disable_help_subcommand(true);
    top.build();
    let mut pages = Vec::new();
    walk(&top, &mut pages);
    pages
}

/// A page's name: `drivemeta-model-add`.
fn page_name(command: &clap::Command) -> String {
    command.get_display_name().unwrap_or_else(|| command.get_name()).to_string()
}

/// One page in roff: clap_mangen's sections, then EXIT STATUS and SEE ALSO.
fn render(command: &clap::Command, all: &[clap::Command]) -> std::io::Result<Vec<u8>> {
    // Every page says which drivemeta it documents (a subcommand has no version of its own).
    let man = clap_mangen::Man::new(command.clone())
        .source(concat!("drivemeta ", env!("CARGO_PKG_VERSION")))
        .manual("drivemeta manual");
    let mut page = Vec::new();
    man.render_title(&mut page)?;
    man.render_name_section(&mut page)?;
    man.render_synopsis_section(&mut page)?;
    man.render_description_section(&mut page)?;
    man.render_options_section(&mut page)?;
    if command.get_subcommands().any(|s| !s.is_hide_set()) {
        man.render_subcommands_section(&mut page)?;
    }
    if command.get_after_help().is_some() || command.get_after_long_help().is_some() {
        man.render_extra_section(&mut page)?;
    }
    let mut roff = Roff::new();
    roff.control("SH", ["EXIT STATUS"]);
    for (code, meaning) in EXIT_CODES {
        roff.control("TP", []).text([bold(code.to_string())]).text([roman(meaning.replace('`', ""))]);
    }
    // The parent's page and the other pages of the same parent (for the top: none).
    let name = page_name(command);
    let parent = name.rsplit_once('-').map(|(parent, _)| parent.to_string());
    let related: Vec<String> = all
        .iter()
        .map(page_name)
        .filter(|other| *other != name)
        .filter(|other| match &parent {
            Some(parent) => other == parent || other.rsplit_once('-').is_some_and(|(p, _)| p == parent),
            None => false,
        })
        .collect();
    if !related.is_empty() {
        roff.control("SH", ["SEE ALSO"]);
        let references: Vec<String> = related.iter().map(|page| format!("{page}(1)")).collect();
        roff.text([roman(references.join(", "))]);
    }
    roff.to_writer(&mut page)?;
    if command.get_version().is_some() || command.get_long_version().is_some() {
        man.render_version_section(&mut page)?;
    }
    Ok(page)
}

/// `drivemeta man [COMMAND...]`: the page on standard output. `--out-dir`: every page as a
/// file, their names printed.
pub fn execute(args: &ManArgs) -> anyhow::Result<Option<Vec<u8>>> {
    let all = pages();
    if let Some(dir) = &args.out_dir {
        write_all(&all, dir)?;
        return Ok(None);
    }
    let wanted = std::iter::once("drivemeta").chain(args.command.iter().map(String::as_str)).collect::<Vec<_>>();
    let wanted = wanted.join("-");
    let Some(command) = all.iter().find(|c| page_name(c) == wanted) else {
        let known: Vec<String> = all.iter().skip(1).map(|c| page_name(c).replacen("drivemeta-", "", 1)).collect();
        return Err(UsageError(format!(
            "no page for '{}'; pages: {}",
            args.command.join(" "),
            known.join(", ").replace('-', " ")
        ))
        .into());
    };
    Ok(Some(render(command, &all)?))
}

fn write_all(all: &[clap::Command], dir: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?;
    for command in all {
        let path = dir.join(format!("{}.1", page_name(command)));
        let page = render(command, all)?;
        let mut file = std::fs::File::create(&path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        file.write_all(&page).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        say!("{}", path.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_readmes_exit_codes_are_the_pages() {
        let readme = include_str!("../../README.md");
        let table: Vec<(u8, String)> = readme
            .lines()
            .filter_map(|line| {
                let rest = line.strip_prefix("| `")?;
                let (code, meaning) = rest.split_once("` | ")?;
                Some((code.parse().ok()?, meaning.trim_end_matches(" |").to_string()))
            })
            .collect();
        let ours: Vec<(u8, String)> = EXIT_CODES.iter().map(|(c, m)| (*c, m.to_string())).collect();
        assert_eq!(table, ours);
    }

    #[test]
    fn every_page_it_names_is_there() {
        let all = pages();
        let names: Vec<String> = all.iter().map(page_name).collect();
        assert!(names.contains(&"drivemeta-run".to_string()) && names.contains(&"drivemeta-model-add".to_string()));
        for command in &all {
            let page = String::from_utf8(render(command, &all).unwrap()).unwrap();
            assert!(page.contains(&format!(".TH {} 1", page_name(command))), "{}", &page[..200]);
            assert!(page.contains(".SH \"EXIT STATUS\"") && page.contains("64"), "{page}");
            // clap_mangen writes references as \fBname\fR(1); SEE ALSO plainly.
            for referenced in page.split("drivemeta-").skip(1) {
                let name: String = referenced.chars().take_while(|c| c.is_ascii_lowercase() || *c == '-').collect();
                let name = format!("drivemeta-{}", name.trim_end_matches('-'));
                assert!(names.contains(&name), "{} names {name}, which has no page", page_name(command));
            }
        }
    }
}
