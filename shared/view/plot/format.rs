//! Numbers and labels as the figures (and the report page) print them.

/// The label of the percentile axis at x = 1/(1 − p): `"99.9%"` for x = 1000.
pub fn percentile_label(x: f64) -> String {
    if x.is_nan() || x < 1.0 {
        return String::new();
    }
    let pct = 100.0 * (1.0 - 1.0 / x);
    let decimals = (x.log10().ceil() as i64 - 2).clamp(0, 9) as usize;
    format!("{pct:.decimals$}%")
}

/// A latency in µs as people read it: `"850 µs"`, `"10 ms"`, `"1.5 s"`.
pub fn format_us(us: f64) -> String {
    if us.abs() >= 1e6 {
        format!("{} s", format_number(us / 1e6))
    } else if us.abs() >= 1e3 {
        format!("{} ms", format_number(us / 1e3))
    } else {
        format!("{} µs", format_number(us))
    }
}

/// A number with at most 4 significant digits and no trailing zeros: `10`, `0.25`, `1234`.
pub fn format_number(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let digits = v.abs().log10().floor() as i64;
    let decimals = (3 - digits).clamp(0, 9) as usize;
    let s = format!("{v:.decimals$}");
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

/// Escapes `& < > " '` for XML text and attributes.
pub fn xml_escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&apos;"),
            c => out.push(c),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentile_labels_name_the_percentile_of_each_decade() {
        let labels: Vec<String> = [1.0, 2.0, 10.0, 100.0, 1e3, 1e4, 1e5].iter().map(|&x| percentile_label(x)).collect();
        assert_eq!(labels, ["0%", "50%", "90%", "99%", "99.9%", "99.99%", "99.999%"]);
    }
}
