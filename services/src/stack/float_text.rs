//! An `f64` as the flight log writes it: exactly the text of Rust's `{:e}` (shortest round-trip
//! digits, `d.ddde-N`, `0e0`, `-0e0`, `NaN`, `inf`), about five times faster than `write!`.
//!
//! The digits come from `zmij` (the shortest that read back as the same value and, of those,
//! the closest to it: the digits of `{:e}` too), laid out here as `{:e}` lays them out. The two
//! differ only on an exact tie, a value exactly halfway between two shortest candidates: `{:e}`
//! rounds the half up, zmij to the even digit (9437588399173.8125 is `9.437588399173813e12` in
//! Rust, `...812` in zmij). So every value where such a tie, or a candidate on the edge of the
//! rounding interval, can occur goes to `{:e}` itself:
//!
//! * a tie needs both neighbours of the value at the `k`-th digit to read back as it, so the
//!   spacing `10^(E-k+1)` of the `k`-digit grid is at most one ulp `<= v 2^-52`: `k >= 16`
//!   for a normal number, and `v = (10 D +- 5) 10^(E-k)` exactly; [`is_tie`] checks that in
//!   integers (`v = M 2^-b`, `M` odd: `M 5^a == 10 D +- 5` and `b == a`, with `a = k - E`);
//! * the edges of the rounding interval, `(2 M +- 1) 2^-(b+1)` with a 54-bit numerator, have
//!   more than 19 significant decimals below `2^49` (`b >= 4`), so no candidate of at most 17
//!   digits lies on one there: the fast path takes normal numbers below `2^49` (5.6e14) only,
//!   the rest (subnormal, huge, non-finite) is written by `{:e}`.
//!
//! The flight log's values (metres, radians, newtons, seconds) are all far inside the fast path.

use std::fmt::Write as _;

/// Appends `v` to `out` as `format!("{v:e}")` would.
pub fn push_exp(out: &mut String, v: f64) {
    if v == 0.0 {
        out.push_str(if v.is_sign_negative() { "-0e0" } else { "0e0" });
        return;
    }
    let a = v.abs();
    // Normal and below 2^49 (a NaN fails both comparisons).
    if (f64::MIN_POSITIVE..FAST_BELOW).contains(&a) {
        let mut buffer = zmij::Buffer::new();
        if let Some(d) = Decimal::parse(buffer.format_finite(a).as_bytes())
            && !is_tie(a, &d)
        {
            d.write(out, v < 0.0);
            return;
        }
    }
    let _ = write!(out, "{v:e}");
}

/// 2^49: below it, no rounding-interval edge is a decimal of at most 17 digits.
const FAST_BELOW: f64 = 562_949_953_421_312.0;

/// Shortest digits `D` (no leading or trailing zero, at most 17) and the decimal exponent of
/// the first: the value is `D[0].D[1..] * 10^exp10`.
struct Decimal {
    digits: [u8; 24],
    len: usize,
    exp10: i32,
}

impl Decimal {
    /// Reads zmij's text of a positive finite value: `123.45`, `0.00012`, `1.5e-7`, `1e+21`.
    fn parse(s: &[u8]) -> Option<Decimal> {
        let mut d = Decimal {
            digits: [0; 24],
            len: 0,
            exp10: 0,
        };
        // The exponent, if any, is in the last five bytes (`e-324`).
        let tail = s.len().saturating_sub(5);
        let (m, exp) = match s[tail..].iter().position(|&c| c == b'e') {
            Some(i) => (&s[..tail + i], parse_exp(&s[tail + i + 1..])?),
            None => (s, 0),
        };
        let put = |d: &mut Decimal, part: &[u8]| {
            let end = d.len + part.len();
            let ok = end <= d.digits.len() && part.iter().all(u8::is_ascii_digit);
            if ok {
                d.digits[d.len..end].copy_from_slice(part);
                d.len = end;
            }
            ok
        };
        if let [b'0', b'.', frac @ ..] = m {
            // 0.000ddd
            let zeros = frac.iter().take_while(|&&c| c == b'0').count();
            put(&mut d, &frac[zeros..]).then_some(())?;
            d.exp10 = -(zeros as i32) - 1 + exp;
        } else {
            // ddd.ddd, ddd or d.ddd (before an exponent)
            let dot = m.iter().position(|&c| c == b'.').unwrap_or(m.len());
            put(&mut d, &m[..dot]).then_some(())?;
            put(&mut d, m.get(dot + 1..).unwrap_or(&[])).then_some(())?;
            d.exp10 = dot as i32 - 1 + exp;
        }
        while d.len > 1 && d.digits[d.len - 1] == b'0' {
            d.len -= 1;
        }
        (d.len >= 1 && d.len <= 17 && d.digits[0] != b'0').then_some(d)
    }

    /// Appends `[-]D[0][.D[1..]]e<exp10>` to `out`, in one piece.
    fn write(&self, out: &mut String, negative: bool) {
        let mut text = [0u8; 32];
        let mut n = 0;
        if negative {
            text[0] = b'-';
            n = 1;
        }
        text[n] = self.digits[0];
        n += 1;
        if self.len > 1 {
            text[n] = b'.';
            text[n + 1..n + self.len].copy_from_slice(&self.digits[1..self.len]);
            n += self.len;
        }
        text[n] = b'e';
        n += 1;
        let mut e = self.exp10;
        if e < 0 {
            text[n] = b'-';
            n += 1;
            e = -e;
        }
        let e = e as u32;
        if e >= 100 {
            text[n] = b'0' + (e / 100) as u8;
            n += 1;
        }
        if e >= 10 {
            text[n] = b'0' + (e / 10 % 10) as u8;
            n += 1;
        }
        text[n] = b'0' + (e % 10) as u8;
        n += 1;
        // ASCII only: valid UTF-8.
        out.push_str(std::str::from_utf8(&text[..n]).expect("ASCII"));
    }

    /// The digits as an integer.
    fn value(&self) -> u64 {
        self.digits[..self.len]
            .iter()
            .fold(0, |n, &c| n * 10 + u64::from(c - b'0'))
    }
}

fn parse_exp(s: &[u8]) -> Option<i32> {
    let (negative, digits) = match s.first()? {
        b'-' => (true, &s[1..]),
        b'+' => (false, &s[1..]),
        _ => (false, s),
    };
    if digits.is_empty() || digits.len() > 3 || !digits.iter().all(u8::is_ascii_digit) {
        return None;
    }
    let n = digits
        .iter()
        .fold(0i32, |n, &c| n * 10 + i32::from(c - b'0'));
    Some(if negative { -n } else { n })
}

/// Whether positive normal `a` (below 2^49) lies exactly halfway between `d` and one of its
/// neighbours at `d`'s last digit: `a = (10 D +- 5) 10^(exp10 - len)`.
fn is_tie(a: f64, d: &Decimal) -> bool {
    // The midpoint's last digit (the 5) is at 10^(exp10 - len); a = M 2^-b, M odd, b > 0 below
    // 2^49 for a value with a fraction (an integer below 2^49 has at most 15 digits: exact).
    let pow = i64::from(d.exp10) - d.len as i64;
    if d.len < 16 || pow >= 0 {
        return false;
    }
    let digits_after = (-pow) as u32; // a in the identity M 5^a 2^a = N 2^b
    let bits = a.to_bits();
    let biased = ((bits >> 52) & 0x7ff) as i64;
    let mantissa = (bits & ((1 << 52) - 1)) | (1 << 52);
    let twos = mantissa.trailing_zeros();
    let odd = u128::from(mantissa >> twos);
    // a = mantissa 2^(biased - 1075) = odd 2^-b
    let b = 1075 - biased - i64::from(twos);
    if b != i64::from(digits_after) || digits_after > 27 {
        return false;
    }
    let lhs = odd * 5u128.pow(digits_after);
    let n = u128::from(d.value()) * 10;
    lhs == n + 5 || lhs + 5 == n
}

/// Appends `v` to `out` as `format!("{v}")` would.
pub fn push_u64(out: &mut String, v: u64) {
    let mut buf = [0u8; 20];
    out.push_str(std::str::from_utf8(u64_digits(v, &mut buf)).expect("ASCII digits"));
}

/// The decimal digits of `v` (as `format!("{v}")`), written at the end of `buf`.
pub fn u64_digits(mut v: u64, buf: &mut [u8; 20]) -> &[u8] {
    let mut i = buf.len();
    loop {
        i -= 1;
        buf[i] = b'0' + (v % 10) as u8;
        v /= 10;
        if v == 0 {
            break;
        }
    }
    &buf[i..]
}

#[cfg(test)]
mod tests {
    //! Against `{:e}` itself, on the values the flight log writes and on the hard ones.

    use super::*;

    fn assert_as_rust(v: f64) {
        let mut fast = String::new();
        push_exp(&mut fast, v);
        assert_eq!(fast, format!("{v:e}"), "{v:?} (bits {:#x})", v.to_bits());
        if !v.is_nan() {
            assert_eq!(
                fast.parse::<f64>().unwrap().to_bits(),
                v.to_bits(),
                "{fast}"
            );
        }
    }

    /// xorshift64: reproducible without a dependency.
    fn numbers(seed: u64) -> impl Iterator<Item = u64> {
        let mut s = seed;
        std::iter::repeat_with(move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            s
        })
    }

    #[test]
    fn special_values_powers_of_ten_and_their_neighbours_read_as_in_rust() {
        for v in [
            0.0,
            -0.0,
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::MAX,
            f64::MIN,
            f64::MIN_POSITIVE,
            5e-324,
            f64::EPSILON,
            1e308,
            FAST_BELOW,
            FAST_BELOW.next_down(),
            9.81,
            0.00025,
            1.0 / 3.0,
        ] {
            assert_as_rust(v);
        }
        for e in -320..=308 {
            for m in [
                1.0,
                2.0,
                5.0,
                9.999_999_999_999_999,
                1.000_000_000_000_000_2,
            ] {
                let v = m * 10f64.powi(e);
                for w in [v, -v, v.next_up(), v.next_down()] {
                    assert_as_rust(w);
                }
            }
        }
    }

    #[test]
    fn exact_ties_are_rounded_up_as_rust_rounds_them() {
        // Each is exactly halfway between two shortest candidates.
        for v in [
            9_437_588_399_173.0 + 0.8125,
            22_978_727_526_528.0 + 0.0625,
            98_913_496_990_413.0 + 0.125,
            1.0 + 2f64.powi(-17),
            -(1.0 + 2f64.powi(-17)),
            3.0 + 2f64.powi(-16),
        ] {
            assert_as_rust(v);
        }
        // Few-bit values near every magnitude: the only ones that can tie.
        for (n, r) in numbers(7).take(200_000).enumerate() {
            let bits = 1 + (n % 40) as i32;
            let m = (r >> (64 - bits)) as f64;
            let v = m * 2f64.powi((r % 97) as i32 - 60);
            assert_as_rust(v);
        }
    }

    #[test]
    fn random_doubles_and_flight_log_magnitudes_read_as_in_rust() {
        for r in numbers(0x9e37_79b9_7f4a_7c15).take(300_000) {
            assert_as_rust(f64::from_bits(r));
            let u = (r >> 11) as f64 / (1u64 << 53) as f64;
            assert_as_rust((u - 0.5) * 20.0);
            assert_as_rust(u * 1e-9);
            assert_as_rust(10f64.powf(-12.0 + 30.0 * u));
        }
        for tick in 0..100_000u64 {
            assert_as_rust(tick as f64 / 4000.0);
        }
    }

    #[test]
    fn integers_read_as_in_rust() {
        for v in [0, 1, 9, 10, 4001, u64::MAX, 1_234_567_891] {
            let mut s = String::new();
            push_u64(&mut s, v);
            assert_eq!(s, v.to_string());
        }
    }
}
