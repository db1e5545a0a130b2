//! Second-order Taylor jets: forward-mode automatic differentiation in one variable.
//!
//! A [`Jet`] carries a quantity `f(q)` together with its exact first and second
//! derivatives with respect to the crank angle, `(f, df/dq, d2f/dq2)`. Every arithmetic
//! operation and elementary function applies the chain rule to all three, so running the
//! closed-form kinematics on jets yields the velocity coefficients `dr_i/dq` (the paper's
//! Eq. 13 with `qd = 1`) and the velocity-product coefficients `d2r_i/dq2` (Eq. 14 with
//! `qdd = 0`, divided by `qd^2`) to machine precision, with no finite differences and no
//! hand-derived formulas that could drift away from the position code.
//!
//! Storage is three `f64` and every operation is inlined, so a jet costs about three
//! times the plain arithmetic and never allocates.

use core::ops::{Add, Div, Mul, Neg, Sub};

/// `(value, d/dq, d2/dq2)` of a scalar function of the crank angle `q`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Jet {
    /// f(q).
    pub v: f64,
    /// df/dq.
    pub d1: f64,
    /// d2f/dq2.
    pub d2: f64,
}

impl Jet {
    /// A constant (derivatives zero).
    #[inline]
    pub const fn cst(v: f64) -> Jet {
        Jet {
            v,
            d1: 0.0,
            d2: 0.0,
        }
    }

    /// The independent variable itself, `q`: derivatives `(1, 0)`.
    #[inline]
    pub const fn var(v: f64) -> Jet {
        Jet {
            v,
            d1: 1.0,
            d2: 0.0,
        }
    }

    /// Apply a scalar function given its value and first two derivatives at `self.v`:
    /// `(f(g))' = f'(g) g'`, `(f(g))'' = f''(g) g'^2 + f'(g) g''`.
    #[inline]
    fn chain(self, f: f64, df: f64, ddf: f64) -> Jet {
        Jet {
            v: f,
            d1: df * self.d1,
            d2: ddf * self.d1 * self.d1 + df * self.d2,
        }
    }

    /// sin.
    #[inline]
    pub fn sin(self) -> Jet {
        let (s, c) = self.v.sin_cos();
        self.chain(s, c, -s)
    }

    /// cos.
    #[inline]
    pub fn cos(self) -> Jet {
        let (s, c) = self.v.sin_cos();
        self.chain(c, -s, -c)
    }

    /// (sin, cos) in one call.
    #[inline]
    pub fn sin_cos(self) -> (Jet, Jet) {
        let (s, c) = self.v.sin_cos();
        (self.chain(s, c, -s), self.chain(c, -s, -c))
    }

    /// Square root; the caller guarantees `self.v > 0` (at 0 the derivative is infinite).
    #[inline]
    pub fn sqrt(self) -> Jet {
        let r = self.v.sqrt();
        let df = 0.5 / r;
        self.chain(r, df, -0.5 * df / self.v)
    }

    /// Reciprocal; the caller guarantees `self.v != 0`.
    #[inline]
    pub fn recip(self) -> Jet {
        let r = 1.0 / self.v;
        self.chain(r, -r * r, 2.0 * r * r * r)
    }

    /// arccos; the caller guarantees `|self.v| < 1` (at +-1 the derivative is infinite).
    #[inline]
    pub fn acos(self) -> Jet {
        let s2 = 1.0 - self.v * self.v;
        let s = s2.sqrt();
        let df = -1.0 / s;
        // d/dx (-(1-x^2)^(-1/2)) = -x (1-x^2)^(-3/2)
        self.chain(self.v.acos(), df, df * self.v / s2)
    }

    /// Four-quadrant arctangent `atan2(self, x)`; the caller guarantees `(self, x) != 0`.
    #[inline]
    pub fn atan2(self, x: Jet) -> Jet {
        let y = self;
        let r2 = x.v * x.v + y.v * y.v;
        // theta' = (x y' - y x') / r2 ; differentiate the quotient once more.
        let num = x.v * y.d1 - y.v * x.d1;
        let d1 = num / r2;
        let num_d = x.v * y.d2 - y.v * x.d2; // (x y' - y x')' = x y'' - y x''
        let r2_d = 2.0 * (x.v * x.d1 + y.v * y.d1);
        let d2 = (num_d * r2 - num * r2_d) / (r2 * r2);
        Jet {
            v: y.v.atan2(x.v),
            d1,
            d2,
        }
    }

    /// Multiply by a plain number.
    #[inline]
    pub fn scale(self, k: f64) -> Jet {
        Jet {
            v: self.v * k,
            d1: self.d1 * k,
            d2: self.d2 * k,
        }
    }

    /// True when value and both derivatives are finite.
    #[inline]
    pub fn is_finite(self) -> bool {
        self.v.is_finite() && self.d1.is_finite() && self.d2.is_finite()
    }
}

impl Add for Jet {
    type Output = Jet;
    #[inline]
    fn add(self, o: Jet) -> Jet {
        Jet {
            v: self.v + o.v,
            d1: self.d1 + o.d1,
            d2: self.d2 + o.d2,
        }
    }
}

impl Sub for Jet {
    type Output = Jet;
    #[inline]
    fn sub(self, o: Jet) -> Jet {
        Jet {
            v: self.v - o.v,
            d1: self.d1 - o.d1,
            d2: self.d2 - o.d2,
        }
    }
}

impl Neg for Jet {
    type Output = Jet;
    #[inline]
    fn neg(self) -> Jet {
        Jet {
            v: -self.v,
            d1: -self.d1,
            d2: -self.d2,
        }
    }
}

impl Mul for Jet {
    type Output = Jet;
    #[inline]
    fn mul(self, o: Jet) -> Jet {
        Jet {
            v: self.v * o.v,
            d1: self.d1 * o.v + self.v * o.d1,
            d2: self.d2 * o.v + 2.0 * self.d1 * o.d1 + self.v * o.d2,
        }
    }
}

impl Div for Jet {
    type Output = Jet;
    #[inline]
    #[allow(clippy::suspicious_arithmetic_impl)] // a / b = a * (1/b) is the quotient rule
    fn div(self, o: Jet) -> Jet {
        self * o.recip()
    }
}

/// A 3-vector of jets: a point or direction together with its first two q-derivatives.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Jet3(pub [Jet; 3]);

impl Jet3 {
    /// A constant vector.
    #[inline]
    pub const fn cst(v: [f64; 3]) -> Jet3 {
        Jet3([Jet::cst(v[0]), Jet::cst(v[1]), Jet::cst(v[2])])
    }

    /// Values.
    #[inline]
    pub fn v(&self) -> [f64; 3] {
        [self.0[0].v, self.0[1].v, self.0[2].v]
    }

    /// First derivatives d/dq.
    #[inline]
    pub fn d1(&self) -> [f64; 3] {
        [self.0[0].d1, self.0[1].d1, self.0[2].d1]
    }

    /// Second derivatives d2/dq2.
    #[inline]
    pub fn d2(&self) -> [f64; 3] {
        [self.0[0].d2, self.0[1].d2, self.0[2].d2]
    }

    /// Dot product.
    #[inline]
    pub fn dot(&self, o: &Jet3) -> Jet {
        self.0[0] * o.0[0] + self.0[1] * o.0[1] + self.0[2] * o.0[2]
    }

    /// Cross product.
    #[inline]
    pub fn cross(&self, o: &Jet3) -> Jet3 {
        let [a0, a1, a2] = self.0;
        let [b0, b1, b2] = o.0;
        Jet3([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])
    }

    /// Multiply by a jet scalar.
    #[inline]
    pub fn mul_jet(&self, k: Jet) -> Jet3 {
        Jet3([self.0[0] * k, self.0[1] * k, self.0[2] * k])
    }

    /// Multiply by a plain number.
    #[inline]
    pub fn scale(&self, k: f64) -> Jet3 {
        Jet3([self.0[0].scale(k), self.0[1].scale(k), self.0[2].scale(k)])
    }

    /// True when all components are finite.
    #[inline]
    pub fn is_finite(&self) -> bool {
        self.0.iter().all(|j| j.is_finite())
    }
}

impl Add for Jet3 {
    type Output = Jet3;
    #[inline]
    fn add(self, o: Jet3) -> Jet3 {
        Jet3([self.0[0] + o.0[0], self.0[1] + o.0[1], self.0[2] + o.0[2]])
    }
}

impl Sub for Jet3 {
    type Output = Jet3;
    #[inline]
    fn sub(self, o: Jet3) -> Jet3 {
        Jet3([self.0[0] - o.0[0], self.0[1] - o.0[1], self.0[2] - o.0[2]])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Fourth-order central finite differences of a plain function, to check a jet's
    /// derivatives.
    fn fd(f: impl Fn(f64) -> f64, x: f64) -> (f64, f64) {
        let h = 1e-3;
        let (p1, m1, p2, m2) = (f(x + h), f(x - h), f(x + 2.0 * h), f(x - 2.0 * h));
        let d1 = (8.0 * (p1 - m1) - (p2 - m2)) / (12.0 * h);
        let d2 = (-p2 + 16.0 * p1 - 30.0 * f(x) + 16.0 * m1 - m2) / (12.0 * h * h);
        (d1, d2)
    }

    fn check(j: Jet, f: impl Fn(f64) -> f64, x: f64) {
        let (d1, d2) = fd(&f, x);
        assert!((j.v - f(x)).abs() < 1e-14, "value {} vs {}", j.v, f(x));
        assert!(
            (j.d1 - d1).abs() < 1e-9 * (1.0 + d1.abs()),
            "d1 {} vs {d1}",
            j.d1
        );
        assert!(
            (j.d2 - d2).abs() < 1e-6 * (1.0 + d2.abs()),
            "d2 {} vs {d2}",
            j.d2
        );
    }

    #[test]
    fn elementary_functions_match_finite_differences() {
        for &x in &[0.3, 0.7, 1.1] {
            let q = Jet::var(x);
            // A composite through every operation.
            let g = |x: f64| {
                let a = x.sin() * x.cos() + 2.0;
                (a.sqrt() / (x + 2.0)).acos() + (x * x).atan2(x.cos() - 2.0)
            };
            let a = q.sin() * q.cos() + Jet::cst(2.0);
            let j =
                (a.sqrt() / (q + Jet::cst(2.0))).acos() + (q * q).atan2(q.cos() - Jet::cst(2.0));
            check(j, g, x);
            check(q.recip(), |x| 1.0 / x, x);
            check(-q * q - q, |x| -x * x - x, x);
        }
    }

    #[test]
    fn cross_product_obeys_the_product_rule() {
        let q = Jet::var(0.4);
        let (s, c) = q.sin_cos();
        let a = Jet3([c, s, q]);
        let b = Jet3([q * q, Jet::cst(1.0), s]);
        let x = a.cross(&b);
        // d/dq (a x b) = a' x b + a x b'
        let ad = a.d1();
        let bd = b.d1();
        let av = a.v();
        let bv = b.v();
        let cr = |u: [f64; 3], v: [f64; 3]| {
            [
                u[1] * v[2] - u[2] * v[1],
                u[2] * v[0] - u[0] * v[2],
                u[0] * v[1] - u[1] * v[0],
            ]
        };
        let t1 = cr(ad, bv);
        let t2 = cr(av, bd);
        for k in 0..3 {
            assert!((x.d1()[k] - (t1[k] + t2[k])).abs() < 1e-15);
        }
    }
}
