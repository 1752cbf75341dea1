//! The angles in the graph: V's heads decoded into radians as [`ssv_core::viewpoint::decode_angle`]
//! does, and the rotation calibration's `R_truth = Q R(v)` with its Euler angles read back as
//! [`ssv_core::rotation::viewpoint_from_matrix`] does, from standard operators.

use super::graph::Graph;

/// Below this `|cos e|` the calibrated rotation is treated as gimbal locked (as in
/// `viewpoint_from_matrix`): the tilt is set to 0 and the in-plane rotation goes to the azimuth.
const GIMBAL_LOCK: f32 = 1.5e-8;

impl Graph {
    /// One angle (N, 1) in radians from its `log_ccss` (N, 2) and sign logits (N, 4): the
    /// magnitudes `sqrt(softmax(log_ccss))`, the signs of the arg-max class (0 = (+, +),
    /// 1 = (+, -), 2 = (-, +), 3 = (-, -) for (cos, sin)), then atan2.
    pub(crate) fn decode_angle(&mut self, log_ccss: &str, sign_logits: &str) -> String {
        use super::graph::Attr;
        let p = self.op("Softmax", &[log_ccss], vec![Attr::Int("axis", 1)], "ccss");
        let magnitude = self.unary("Sqrt", &p);
        let cos = self.columns(&magnitude, 0, 1);
        let sin = self.columns(&magnitude, 1, 2);
        let class = self.op(
            "ArgMax",
            &[sign_logits],
            vec![Attr::Int("axis", 1), Attr::Int("keepdims", 1)],
            "sign_class",
        );
        let (one, two) = (self.ints(&[1]), self.ints(&[2]));
        let cos_negative = self.binary("Greater", &class, &one);
        let odd = self.binary("Mod", &class, &two);
        let sin_negative = self.binary("Equal", &odd, &one);
        let minus_cos = self.unary("Neg", &cos);
        let minus_sin = self.unary("Neg", &sin);
        let cos = self.select(&cos_negative, &minus_cos, &cos);
        let sin = self.select(&sin_negative, &minus_sin, &sin);
        self.atan2(&sin, &cos)
    }

    /// `[azimuth, elevation, tilt]` (each (N, 1), radians) of `Q R(raw)`, with `R = R_az(a)
    /// R_el(e) R_ct(t)` (see `ssv_core::rotation`).
    pub(crate) fn rotate_viewpoint(&mut self, raw: &[String], q: &[[f64; 3]; 3]) -> [String; 3] {
        let [a, e, t] = [&raw[0], &raw[1], &raw[2]];
        let (sa, ca) = (self.unary("Sin", a), self.unary("Cos", a));
        let (se, ce) = (self.unary("Sin", e), self.unary("Cos", e));
        let (st, ct) = (self.unary("Sin", t), self.unary("Cos", t));
        let mul = |g: &mut Self, x: &str, y: &str| g.binary("Mul", x, y);
        // Rows of R(raw): see the matrix multiplied out in ssv_core::rotation.
        let sa_se = mul(self, &sa, &se);
        let ca_se = mul(self, &ca, &se);
        let r00 = {
            let x = mul(self, &ca, &ct);
            let y = mul(self, &sa_se, &st);
            self.binary("Add", &x, &y)
        };
        let r01 = {
            let x = mul(self, &sa_se, &ct);
            let y = mul(self, &ca, &st);
            self.binary("Sub", &x, &y)
        };
        let r02 = mul(self, &sa, &ce);
        let r10 = mul(self, &ce, &st);
        let r11 = mul(self, &ce, &ct);
        let r12 = self.unary("Neg", &se);
        let r20 = {
            let x = mul(self, &ca_se, &st);
            let y = mul(self, &sa, &ct);
            self.binary("Sub", &x, &y)
        };
        let r21 = {
            let x = mul(self, &sa, &st);
            let y = mul(self, &ca_se, &ct);
            self.binary("Add", &x, &y)
        };
        let r22 = mul(self, &ca, &ce);
        let r = [[r00, r01, r02], [r10, r11, r12], [r20, r21, r22]];
        // m = Q r, entry by entry, with Q's entries as constants.
        let entry = |g: &mut Self, i: usize, j: usize| {
            let mut sum: Option<String> = None;
            for (k, row) in r.iter().enumerate() {
                let qik = g.scalar(q[i][k] as f32);
                let term = g.binary("Mul", &qik, &row[j]);
                sum = Some(match sum {
                    None => term,
                    Some(s) => g.binary("Add", &s, &term),
                });
            }
            sum.expect("three terms")
        };
        let m00 = entry(self, 0, 0);
        let m02 = entry(self, 0, 2);
        let m10 = entry(self, 1, 0);
        let m11 = entry(self, 1, 1);
        let m12 = entry(self, 1, 2);
        let m20 = entry(self, 2, 0);
        let m22 = entry(self, 2, 2);
        let cos_e = {
            let x = mul(self, &m10, &m10);
            let y = mul(self, &m11, &m11);
            let sum = self.binary("Add", &x, &y);
            self.unary("Sqrt", &sum)
        };
        let minus_m12 = self.unary("Neg", &m12);
        let elevation = self.atan2(&minus_m12, &cos_e);
        let lock = {
            let threshold = self.scalar(GIMBAL_LOCK);
            self.binary("Less", &cos_e, &threshold)
        };
        let azimuth = self.atan2(&m02, &m22);
        let locked_azimuth = {
            let minus_m20 = self.unary("Neg", &m20);
            self.atan2(&minus_m20, &m00)
        };
        let azimuth = self.select(&lock, &locked_azimuth, &azimuth);
        let tilt = self.atan2(&m10, &m11);
        let zero = self.scalar(0.0);
        let tilt = self.select(&lock, &zero, &tilt);
        [azimuth, elevation, tilt]
    }
}
