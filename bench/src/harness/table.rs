//! What the benchmark tables share: microsecond cells, the load average in the header, the
//! latency columns of a row and Markdown table text.

use runtime::stats::Percentiles;
use serde::Serialize;

/// Microseconds with one decimal, for table cells.
pub(crate) fn us(value_ns: u64) -> String {
    format!("{:.1}", value_ns as f64 / 1000.0)
}

/// The 1, 5 and 15 minute load averages (`/proc/loadavg`), for the table headers;
/// "unknown (why)" if unreadable.
pub(crate) fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|text| {
            text.split_whitespace()
                .take(3)
                .collect::<Vec<_>>()
                .join(" ")
        })
        .unwrap_or_else(|e| format!("unknown ({e})"))
}

/// The latency figures of a table row, flattened into the row's JSON (`min_ns` ...
/// `mean_ns`); the count of values stays in the row, since rows put other keys next to it.
#[derive(Debug, Clone, Copy, Serialize)]
pub(crate) struct Latency {
    pub(crate) min_ns: u64,
    pub(crate) p50_ns: u64,
    pub(crate) p90_ns: u64,
    pub(crate) p99_ns: u64,
    pub(crate) p999_ns: u64,
    pub(crate) max_ns: u64,
    pub(crate) mean_ns: f64,
}

impl Latency {
    pub(crate) fn new(p: &Percentiles) -> Self {
        Self {
            min_ns: p.min,
            p50_ns: p.p50,
            p90_ns: p.p90,
            p99_ns: p.p99,
            p999_ns: p.p999,
            max_ns: p.max,
            mean_ns: p.mean,
        }
    }

    /// The cells under the columns `p50 | p90 | p99 | p99.9 | max` [us].
    pub(crate) fn cells(&self) -> [String; 5] {
        [
            us(self.p50_ns),
            us(self.p90_ns),
            us(self.p99_ns),
            us(self.p999_ns),
            us(self.max_ns),
        ]
    }
}

/// A Markdown table: the header line, the separator line, then one line per row.
pub(crate) struct MarkdownTable {
    text: String,
}

impl MarkdownTable {
    pub(crate) fn new(columns: &[&str]) -> Self {
        let mut table = Self {
            text: String::new(),
        };
        table.line(columns.iter().copied());
        table.line(columns.iter().map(|_| "---"));
        table
    }

    /// Appends one row; `cells` are the columns in order.
    pub(crate) fn row<S: AsRef<str>>(&mut self, cells: impl IntoIterator<Item = S>) {
        self.line(cells);
    }

    fn line<S: AsRef<str>>(&mut self, cells: impl IntoIterator<Item = S>) {
        self.text.push('|');
        for cell in cells {
            self.text.push(' ');
            self.text.push_str(cell.as_ref());
            self.text.push_str(" |");
        }
        self.text.push('\n');
    }

    /// The table's text, ending with a newline.
    pub(crate) fn into_text(self) -> String {
        self.text
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_markdown_table_has_a_header_a_separator_and_one_line_per_row() {
        let mut table = MarkdownTable::new(&["size", "p50"]);
        table.row(["128".to_string(), us(1_240)]);
        table.row(["8192", "-"]);
        assert_eq!(
            table.into_text(),
            "| size | p50 |\n| --- | --- |\n| 128 | 1.2 |\n| 8192 | - |\n"
        );
    }

    #[test]
    fn latency_cells_are_the_five_percentile_columns_in_microseconds() {
        let latency = Latency {
            min_ns: 1,
            p50_ns: 1_000,
            p90_ns: 2_000,
            p99_ns: 3_000,
            p999_ns: 4_000,
            max_ns: 5_000,
            mean_ns: 1.5,
        };
        assert_eq!(latency.cells(), ["1.0", "2.0", "3.0", "4.0", "5.0"]);
    }
}
