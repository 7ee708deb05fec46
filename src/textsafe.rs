//! Text from files and operators made safe for where it is shown: a
//! terminal (control characters would retitle it, move the cursor or
//! clear the screen: `ESC]0;…`) and a CSV cell that a spreadsheet opens
//! (a cell starting with `=`, `+`, `-`, `@`, TAB or CR is taken as a
//! formula: `=HYPERLINK(…)`).

/// `s` with every control character (C0, DEL, C1) written as `\u{..}`,
/// for terminal output; everything else unchanged.
pub fn escape_control(s: &str) -> String {
    if !s.chars().any(char::is_control) {
        return s.to_string();
    }
    let mut out = String::with_capacity(s.len() + 8);
    for c in s.chars() {
        if c.is_control() {
            out.push_str(&format!("\\u{{{:x}}}", c as u32));
        } else {
            out.push(c);
        }
    }
    out
}

/// `s` as a CSV cell a spreadsheet shows as text: control characters
/// escaped (as [`escape_control`]) and a leading formula character
/// (`=`, `+`, `-`, `@`) neutralised with a leading `'` (the OWASP advice).
/// Numbers, which may start with `-`, are left alone.
pub fn csv_cell(s: &str) -> String {
    let s = escape_control(s);
    let formula = s.starts_with(['=', '+', '-', '@']) && s.parse::<f64>().is_err();
    if formula { format!("'{s}") } else { s }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn control_characters_are_escaped() {
        assert_eq!(escape_control("A-1042"), "A-1042");
        assert_eq!(
            escape_control("\u{1b}]0;owned\u{7}A"),
            "\\u{1b}]0;owned\\u{7}A"
        );
        assert_eq!(escape_control("a\0b\u{9b}c"), "a\\u{0}b\\u{9b}c");
        assert_eq!(escape_control("ü λ"), "ü λ");
    }

    #[test]
    fn formula_prefixes_are_neutralised() {
        assert_eq!(csv_cell("=HYPERLINK(\"x\")"), "'=HYPERLINK(\"x\")");
        assert_eq!(csv_cell("+1+2"), "'+1+2");
        assert_eq!(csv_cell("@SUM(A1)"), "'@SUM(A1)");
        assert_eq!(csv_cell("-3.5"), "-3.5");
        assert_eq!(csv_cell("A-1"), "A-1");
        assert_eq!(csv_cell("\tX"), "\\u{9}X");
    }
}
