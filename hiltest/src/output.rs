//! What `hil test` prints and writes: the table (scenario, expectation, measured value,
//! limit, pass/fail, duration), the closing line, and the JUnit XML file CI systems read
//! (one testcase per scenario, one `<failure>` per broken expectation, an `<error>` for a
//! run that failed).

use std::fmt::Write as _;

use crate::expect::format_number;
use crate::runner::{CaseResult, TestSummary};

impl TestSummary {
    /// The table and the closing line.
    pub fn render_table(&self) -> String {
        let mut out = String::new();
        out.push_str("| scenario | expectation | measured | limit | result | duration [s] |\n");
        out.push_str("| --- | --- | --- | --- | --- | --- |\n");
        for case in &self.cases {
            let duration = format!("{:.1}", case.duration_s);
            let mut first = true;
            let mut row = |expectation: &str, measured: String, limit: &str, result: &str| {
                let _ = writeln!(
                    out,
                    "| {} | {} | {measured} | {limit} | {result} | {} |",
                    if first { case.name.as_str() } else { "" },
                    cell(expectation),
                    if first { duration.as_str() } else { "" },
                );
                first = false;
            };
            if let Some(error) = &case.error {
                row(
                    "run",
                    "-".into(),
                    "completes",
                    &format!("ERROR: {}", cell(error)),
                );
            }
            for check in &case.checks {
                let measured = match (check.measured, &check.target) {
                    (Some(v), Some(t)) => format!("{} {} ({t})", format_number(v), check.unit),
                    (Some(v), None) => format!("{} {}", format_number(v), check.unit),
                    (None, _) if check.passed => "held".to_string(),
                    (None, _) => check
                        .values
                        .iter()
                        .find_map(|v| v.error.clone())
                        .map_or_else(|| "-".to_string(), |e| cell(&e)),
                };
                let result = if check.passed { "pass" } else { "FAIL" };
                row(
                    &check.expectation,
                    measured.trim_end().to_string(),
                    &cell(&check.limit),
                    result,
                );
            }
            if case.error.is_none() && case.checks.is_empty() {
                row(
                    "(none: the run completes without a fault)",
                    "-".into(),
                    "-",
                    "pass",
                );
            }
        }
        out.push('\n');
        out.push_str(&self.closing_line());
        out.push('\n');
        for case in self.failed() {
            for line in case.failure_lines() {
                let _ = writeln!(out, "FAILED {}: {line}", case.name);
            }
            if let Some(kept) = &case.kept {
                let _ = writeln!(
                    out,
                    "FAILED {}: recording and plots kept in {}",
                    case.name,
                    kept.display()
                );
            }
        }
        out
    }

    /// `hil test: N scenarios, M expectations: ...; T s (J at a time)`.
    pub fn closing_line(&self) -> String {
        let n_checks: usize = self.cases.iter().map(|c| c.checks.len()).sum();
        let n_failed_checks: usize = self
            .cases
            .iter()
            .map(|c| c.checks.iter().filter(|k| !k.passed).count())
            .sum();
        let n_failed = self.failed().count();
        let verdict = if n_failed == 0 {
            "every expectation held".to_string()
        } else {
            format!(
                "{n_failed} scenario(s) FAILED, {n_failed_checks} expectation(s) broken, {} run(s) failed",
                self.cases.iter().filter(|c| c.error.is_some()).count()
            )
        };
        format!(
            "hil test: {} scenarios, {n_checks} expectations: {verdict}; {:.1} s ({} lockstep at a time)",
            self.cases.len(),
            self.wall_s,
            self.jobs
        )
    }

    /// The JUnit XML document.
    pub fn to_junit(&self) -> String {
        let n_tests = self.cases.len();
        let n_errors = self.cases.iter().filter(|c| c.error.is_some()).count();
        let n_failures = self
            .cases
            .iter()
            .filter(|c| c.error.is_none() && !c.passed)
            .count();
        let mut out = String::new();
        out.push_str("<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n");
        let _ = writeln!(
            out,
            "<testsuites name=\"hil test\" tests=\"{n_tests}\" failures=\"{n_failures}\" errors=\"{n_errors}\" time=\"{:.3}\">",
            self.wall_s
        );
        let _ = writeln!(
            out,
            "  <testsuite name=\"hil test\" tests=\"{n_tests}\" failures=\"{n_failures}\" errors=\"{n_errors}\" skipped=\"0\" time=\"{:.3}\">",
            self.wall_s
        );
        for case in &self.cases {
            junit_case(&mut out, case);
        }
        out.push_str("  </testsuite>\n</testsuites>\n");
        out
    }
}

fn junit_case(out: &mut String, case: &CaseResult) {
    let (classname, name) = match case.name.rsplit_once('/') {
        Some((dir, stem)) => (
            format!("hil test.{}", dir.replace('/', ".")),
            stem.to_string(),
        ),
        None => ("hil test".to_string(), case.name.clone()),
    };
    let _ = writeln!(
        out,
        "    <testcase name=\"{}\" classname=\"{}\" file=\"{}\" time=\"{:.3}\">",
        xml(&name),
        xml(&classname),
        xml(&case.file.display().to_string()),
        case.duration_s
    );
    if let Some(error) = &case.error {
        let _ = writeln!(
            out,
            "      <error message=\"{}\" type=\"run\">{}</error>",
            xml(&format!("run failed: {error}")),
            xml(error)
        );
    }
    for check in case.checks.iter().filter(|c| !c.passed) {
        let _ = writeln!(
            out,
            "      <failure message=\"{}\" type=\"expectation\">{}</failure>",
            xml(&check.message),
            xml(&check.message)
        );
    }
    let mut text = String::new();
    for check in &case.checks {
        let _ = writeln!(
            text,
            "{} {}",
            if check.passed { "pass" } else { "FAIL" },
            check.message
        );
    }
    if let Some(kept) = &case.kept {
        let _ = writeln!(text, "recording and plots kept in {}", kept.display());
    }
    if !text.is_empty() {
        let _ = writeln!(out, "      <system-out>{}</system-out>", xml_text(&text));
    }
    out.push_str("    </testcase>\n");
}

/// XML text content: as [`xml`], line breaks kept as they are.
fn xml_text(text: &str) -> String {
    xml(text).replace("&#10;", "\n")
}

/// A table cell: no `|` or line breaks.
fn cell(text: &str) -> String {
    text.replace('|', "\\|").replace('\n', " ")
}

/// XML text and attribute escaping; characters XML 1.0 cannot hold become U+FFFD.
fn xml(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&apos;"),
            '\n' => out.push_str("&#10;"),
            '\t' | '\r' => out.push(c),
            c if (c as u32) < 0x20 => out.push('\u{fffd}'),
            c => out.push(c),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::runner::CheckResult;

    fn check(metric: &str, passed: bool, message: &str) -> CheckResult {
        CheckResult {
            expectation: format!("{metric} <= 1"),
            metric: metric.to_string(),
            target: None,
            measured: Some(if passed { 0.5 } else { 2.0 }),
            unit: "m".to_string(),
            limit: "<= 1 m".to_string(),
            passed,
            message: message.to_string(),
            values: Vec::new(),
            steps: Vec::new(),
        }
    }

    fn case(name: &str, error: Option<&str>, checks: Vec<CheckResult>) -> CaseResult {
        CaseResult {
            name: name.to_string(),
            file: format!("scenarios/tests/{name}.toml").into(),
            mode: "lockstep".to_string(),
            duration_s: 1.25,
            passed: error.is_none() && checks.iter().all(|c| c.passed),
            error: error.map(str::to_string),
            checks,
            report: None,
            kept: None,
        }
    }

    fn summary() -> TestSummary {
        TestSummary {
            cases: vec![
                case(
                    "seed000/good",
                    None,
                    vec![check("a", true, "a: measured 0.5 m")],
                ),
                case(
                    "seed000/bad",
                    None,
                    vec![
                        check("a", false, "a <= 1: measured 2 m, limit <= 1 m: FAILED"),
                        check("b", true, "b: fine"),
                        check("c", false, "c <= 1: measured 2 m & <more>, limit <= 1 m"),
                    ],
                ),
                case("crashed", Some("controller 1 exited"), vec![]),
            ],
            wall_s: 3.0,
            jobs: 2,
        }
    }

    #[test]
    fn junit_has_a_testcase_per_scenario_and_a_failure_per_broken_expectation() {
        let xml = summary().to_junit();
        assert!(
            xml.contains(r#"<testsuite name="hil test" tests="3" failures="1" errors="1""#),
            "{xml}"
        );
        assert_eq!(xml.matches("<testcase ").count(), 3);
        assert_eq!(xml.matches("<failure ").count(), 2);
        assert_eq!(xml.matches("<error ").count(), 1);
        assert!(
            xml.contains(r#"<testcase name="bad" classname="hil test.seed000""#),
            "{xml}"
        );
        assert!(
            xml.contains(r#"<failure message="a &lt;= 1: measured 2 m, limit &lt;= 1 m: FAILED""#),
            "{xml}"
        );
        assert!(xml.contains("&amp; &lt;more&gt;"), "{xml}");
        assert!(
            xml.contains(r#"<error message="run failed: controller 1 exited" type="run">"#),
            "{xml}"
        );
    }

    #[test]
    fn the_table_has_a_row_per_expectation_and_a_failed_line_per_broken_one() {
        let summary = summary();
        let table = summary.render_table();
        assert!(
            table.contains("| seed000/good | a <= 1 | 0.5 m | <= 1 m | pass | 1.2 |"),
            "{table}"
        );
        assert!(
            table.contains(
                "| seed000/bad | a <= 1 | 2 m | <= 1 m | FAIL | 1.2 |\n|  | b <= 1 | 0.5 m"
            ),
            "{table}"
        );
        assert!(
            table.contains("| crashed | run | - | completes | ERROR: controller 1 exited |"),
            "{table}"
        );
        assert!(
            table.contains("FAILED seed000/bad: a <= 1: measured 2 m, limit <= 1 m: FAILED"),
            "{table}"
        );
        assert!(
            table.contains("FAILED crashed: run failed: controller 1 exited"),
            "{table}"
        );
        assert!(!table.contains("FAILED seed000/good"), "{table}");
        assert!(table.contains("3 scenarios, 4 expectations: 2 scenario(s) FAILED, 2 expectation(s) broken, 1 run(s) failed"), "{table}");
        assert!(!summary.passed());
    }

    #[test]
    fn xml_escapes_what_would_break_the_document() {
        assert_eq!(
            xml("a < b & \"c\"\u{1}"),
            "a &lt; b &amp; &quot;c&quot;\u{fffd}"
        );
    }
}
