//! Reading a clap `--help` text in tests: the part about one flag. Included (`#[path]`) by the
//! command-line tests of the services and of the benches.

/// The part of a `--help` about `flag`: from its line to the next flag's.
pub fn flag_help<'a>(text: &'a str, flag: &str) -> &'a str {
    let start = [" ", "\n"]
        .iter()
        .find_map(|end| text.find(&format!("      {flag}{end}")))
        .unwrap_or_else(|| panic!("no {flag} in:\n{text}"));
    let rest = &text[start + 6..];
    let end = rest
        .match_indices("\n  ")
        .find(|(i, _)| {
            // the next flag's line: indented at most 6 (a value list is indented more)
            let line = &rest[i + 1..];
            let body = line.trim_start_matches(' ');
            line.len() - body.len() <= 6 && body.starts_with('-')
        })
        .map_or(rest.len(), |(i, _)| i);
    &rest[..end]
}
