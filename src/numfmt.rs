//! Numbers in messages. Rust's `{}` for an f64 writes every digit of the
//! decimal expansion, so a typo like `5e-324` came back as a 300-digit
//! `0.000...` and `1e300` as 301 digits (issue 10 item 13). [`Num`] writes the
//! shortest text that reads back to the same value, in exponent form when the
//! number is tiny or huge.

use std::fmt;

/// An f64 for a message: `{}` between 1e-4 and 1e15, `{:e}` outside (both the
/// shortest round-trip digits), so `5e-324` reads `5e-324`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Num(pub f64);

impl fmt::Display for Num {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let x = self.0;
        let a = x.abs();
        if x == 0.0 || !x.is_finite() || (1e-4..1e15).contains(&a) {
            write!(f, "{x}")
        } else {
            write!(f, "{x:e}")
        }
    }
}

#[cfg(test)]
mod tests {
    use super::Num;

    #[test]
    fn tiny_and_huge_numbers_are_short_and_exact() {
        assert_eq!(Num(5e-324).to_string(), "5e-324");
        assert_eq!(Num(-5e-324).to_string(), "-5e-324");
        assert_eq!(Num(1e300).to_string(), "1e300");
        assert_eq!(Num(f64::MAX).to_string(), "1.7976931348623157e308");
        assert_eq!(Num(0.25).to_string(), "0.25");
        assert_eq!(Num(600.0).to_string(), "600");
        assert_eq!(Num(f64::NAN).to_string(), "NaN");
        for x in [5e-324, 1e300, 0.1, 123.456, 1e-5, 3e20] {
            assert_eq!(Num(x).to_string().parse::<f64>().unwrap(), x);
        }
    }
}
