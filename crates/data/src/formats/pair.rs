//! MVSNet `pair.txt`: the number of views N, then for each reference a line
//! with its id and a line `K id₀ s₀ id₁ s₁ …`, best source first. K may be
//! below 10 and lines may end with spaces.

use std::fmt::Write as _;
use std::path::Path;

use crate::error::{read_text, write_bytes, DataError, Result};

/// The ranked sources of one reference view.
#[derive(Clone, Debug, PartialEq)]
pub struct PairEntry {
    /// Reference view id.
    pub reference: usize,
    /// (source id, score), best first.
    pub sources: Vec<(usize, f64)>,
}

/// Reads a pair file.
pub fn read_pair(path: &Path) -> Result<Vec<PairEntry>> {
    parse_pair(&read_text(path)?, path)
}

/// Parses pair-file text; `path` only names the file in errors.
pub fn parse_pair(text: &str, path: &Path) -> Result<Vec<PairEntry>> {
    let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l.trim())).filter(|(_, l)| !l.is_empty());
    let last = text.lines().count().max(1);
    let (n_line, first) = lines.next().ok_or_else(|| DataError::parse(path, 1, "empty pair file"))?;
    let count: usize = first.parse().map_err(|_| DataError::parse(path, n_line, format!("expected the number of views, found `{first}`")))?;
    // Two lines per view: the capacity is what the rest of the file can
    // hold, not what its first line claims.
    let mut entries = Vec::with_capacity(count.min(lines.clone().count() / 2));
    for i in 0..count {
        let (rn, rl) = lines.next().ok_or_else(|| DataError::parse(path, last, format!("file ends after {i} of {count} views")))?;
        let reference: usize = rl.parse().map_err(|_| DataError::parse(path, rn, format!("expected a reference view id, found `{rl}`")))?;
        let (sn, sl) = lines.next().ok_or_else(|| DataError::parse(path, last, format!("view {reference} has no source line")))?;
        let tokens: Vec<&str> = sl.split_whitespace().collect();
        let k: usize = tokens[0].parse().map_err(|_| DataError::parse(path, sn, format!("expected the number of sources, found `{}`", tokens[0])))?;
        if k > (tokens.len() - 1) / 2 || tokens.len() != 1 + 2 * k {
            return Err(DataError::parse(path, sn, format!("{k} sources need {} values after the count, found {}", k.saturating_mul(2), tokens.len() - 1)));
        }
        let sources = (0..k)
            .map(|j| {
                let id = tokens[1 + 2 * j].parse::<usize>().map_err(|_| DataError::parse(path, sn, format!("bad source id `{}`", tokens[1 + 2 * j])))?;
                let score = tokens[2 + 2 * j].parse::<f64>().map_err(|_| DataError::parse(path, sn, format!("bad score `{}`", tokens[2 + 2 * j])))?;
                Ok((id, score))
            })
            .collect::<Result<Vec<_>>>()?;
        entries.push(PairEntry { reference, sources });
    }
    Ok(entries)
}

/// Formats a pair file (trailing space on source lines, as MVSNet's).
pub fn format_pair(entries: &[PairEntry]) -> String {
    let mut s = format!("{}\n", entries.len());
    for e in entries {
        writeln!(s, "{}", e.reference).unwrap();
        write!(s, "{} ", e.sources.len()).unwrap();
        for (id, score) in &e.sources {
            write!(s, "{id} {score:.6} ").unwrap();
        }
        s.push('\n');
    }
    s
}

/// Writes a pair file.
pub fn write_pair(path: &Path, entries: &[PairEntry]) -> Result<()> {
    write_bytes(path, format_pair(entries).as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_short_lists_and_trailing_spaces() {
        let text = "3\n0\n2 1 2.5 2 1.25 \n1\n1 0 3.0   \n2\n0 \n";
        let e = parse_pair(text, Path::new("pair.txt")).unwrap();
        assert_eq!(e.len(), 3);
        assert_eq!(e[0], PairEntry { reference: 0, sources: vec![(1, 2.5), (2, 1.25)] });
        assert_eq!(e[1].sources, vec![(0, 3.0)]);
        assert!(e[2].sources.is_empty());
    }

    #[test]
    fn round_trip() {
        let entries = vec![PairEntry { reference: 5, sources: vec![(3, 10.5), (1, 2.0)] }, PairEntry { reference: 3, sources: vec![(5, 9.25)] }];
        assert_eq!(parse_pair(&format_pair(&entries), Path::new("p")).unwrap(), entries);
    }

    #[test]
    fn errors_name_file_and_line() {
        let short = "2\n0\n2 1 2.5 2\n";
        let msg = parse_pair(short, Path::new("/s/pair.txt")).unwrap_err().to_string();
        assert!(msg.starts_with("/s/pair.txt:3:"), "{msg}");
        let truncated = "2\n0\n1 1 2.5\n";
        assert!(parse_pair(truncated, Path::new("p")).unwrap_err().to_string().contains("after 1 of 2"));
        assert!(parse_pair("x\n", Path::new("p")).unwrap_err().to_string().contains("p:1:"));
    }

    #[test]
    fn huge_counts_are_refused_with_the_line() {
        let err = parse_pair("1000000000000\n0\n1 1 2.0\n", Path::new("/s/pair.txt")).unwrap_err();
        let msg = err.to_string();
        assert!(msg.starts_with("/s/pair.txt:3:") && msg.contains("after 1 of 1000000000000 views"), "{msg}");
        let msg = parse_pair("1\n0\n18446744073709551615 1 2.0\n", Path::new("/s/pair.txt")).unwrap_err().to_string();
        assert!(msg.starts_with("/s/pair.txt:3:") && msg.contains("18446744073709551615"), "{msg}");
        let msg = parse_pair("1\n0\n9223372036854775808 1 2.0\n", Path::new("/s/pair.txt")).unwrap_err().to_string();
        assert!(msg.starts_with("/s/pair.txt:3:") && msg.contains("9223372036854775808"), "{msg}");
    }
}
