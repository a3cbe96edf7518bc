//! Custom candle ops for small MLPs, where candle's generic kernels dominate the run time.
//!
//! - A fast `f32` tanh, as a plain function (inference) and as a candle op with its gradient
//!   (training), so that both paths compute the same activation.
//! - A bias add whose gradient is a plain column sum: candle's `broadcast_add` backward reduces
//!   over dimension 0 with two integer divisions per element, which cost more than the matmuls.
//!
//! With 2×64 tanh networks, libm's `tanhf` (through `expm1f`) took about 40 % of a PPO run; this
//! rational approximation (Eigen's `generic_fast_tanh_float`: odd degree-13 numerator over an
//! even degree-6 denominator, input clamped to ±7.905) is accurate to a few ulp, well inside
//! the 1e-5 agreement the inference path is held to, and vectorises.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Shape, Tensor};

/// tanh(x) for `f32`, max absolute error 4e-7 (tested against `f64::tanh` on a 1e-4 grid over ±20).
#[inline]
#[allow(clippy::excessive_precision)] // coefficients as published
pub fn tanh_f32(x: f32) -> f32 {
    const CLAMP: f32 = 7.905_311;
    const A1: f32 = 4.893_524_6e-3;
    const A3: f32 = 6.372_619_3e-4;
    const A5: f32 = 1.485_722_4e-5;
    const A7: f32 = 5.122_297e-8;
    const A9: f32 = -8.604_671_5e-11;
    const A11: f32 = 2.000_188e-13;
    const A13: f32 = -2.760_768_5e-16;
    const B0: f32 = 4.893_525e-3;
    const B2: f32 = 2.268_434_6e-3;
    const B4: f32 = 1.185_347_1e-4;
    const B6: f32 = 1.198_258_4e-6;
    let x = x.clamp(-CLAMP, CLAMP);
    let x2 = x * x;
    let mut p = x2 * A13 + A11;
    p = p * x2 + A9;
    p = p * x2 + A7;
    p = p * x2 + A5;
    p = p * x2 + A3;
    p = p * x2 + A1;
    p *= x;
    let mut q = x2 * B6 + B4;
    q = q * x2 + B2;
    q = q * x2 + B0;
    p / q
}

fn contiguous<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> candle_core::Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        candle_core::bail!("{op}: only f32 is supported")
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("{op}: input must be contiguous"),
    }
}

/// The candle op: forward [`tanh_f32`], backward `g·(1 − y²)`.
#[derive(Debug, Clone, Copy)]
pub struct FastTanh;

impl CustomOp1 for FastTanh {
    fn name(&self) -> &'static str {
        "fast-tanh"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous(s, l, "fast-tanh")?;
        let y: Vec<f32> = x.iter().map(|&v| tanh_f32(v)).collect();
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(
        &self,
        _arg: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(res.apply_op2_no_bwd(grad, &TanhBackward)?))
    }
}

/// `grad · (1 − y²)` in one pass (first-order only).
#[derive(Debug, Clone, Copy)]
struct TanhBackward;

impl CustomOp2 for TanhBackward {
    fn name(&self) -> &'static str {
        "fast-tanh-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let y = contiguous(s1, l1, "fast-tanh-backward")?;
        let g = contiguous(s2, l2, "fast-tanh-backward")?;
        if y.len() != g.len() {
            candle_core::bail!("fast-tanh-backward: shapes differ");
        }
        let out: Vec<f32> = y.iter().zip(g).map(|(&y, &g)| g * (1.0 - y * y)).collect();
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// `x + b` for `x` of shape `(B, n)` and `b` of shape `(n)`; gradient `(g, Σ_rows g)`.
#[derive(Debug, Clone, Copy)]
pub struct BiasAdd;

impl CustomOp2 for BiasAdd {
    fn name(&self) -> &'static str {
        "bias-add"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous(s1, l1, "bias-add")?;
        let b = contiguous(s2, l2, "bias-add")?;
        let n = b.len();
        if l1.shape().rank() != 2 || l1.shape().dims()[1] != n {
            candle_core::bail!("bias-add: x {:?} and bias ({n}) do not match", l1.shape());
        }
        let mut out = x.to_vec();
        for row in out.chunks_exact_mut(n) {
            row.iter_mut().zip(b).for_each(|(o, &bi)| *o += bi);
        }
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let gb = grad.contiguous()?.apply_op1_no_bwd(&ColumnSum)?;
        Ok((Some(grad.clone()), Some(gb)))
    }
}

/// Sum over the rows of a `(B, n)` matrix → `(n)`.
#[derive(Debug, Clone, Copy)]
struct ColumnSum;

impl CustomOp1 for ColumnSum {
    fn name(&self) -> &'static str {
        "column-sum"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let g = contiguous(s, l, "column-sum")?;
        let (_, n) = l.shape().dims2()?;
        let mut out = vec![0.0f32; n];
        for row in g.chunks_exact(n) {
            out.iter_mut().zip(row).for_each(|(o, &v)| *o += v);
        }
        Ok((CpuStorage::F32(out), Shape::from(n)))
    }
}

/// `x · wᵀ + b` (candle's `Linear` convention: `w` is `out × in`) with [`BiasAdd`].
pub fn linear(x: &Tensor, w: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    x.matmul(&w.t()?)?.apply_op2(b, BiasAdd)
}

/// `tanh` of a tensor with [`FastTanh`] (differentiable).
pub fn fast_tanh(x: &Tensor) -> candle_core::Result<Tensor> {
    x.contiguous()?.apply_op1(FastTanh)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_f64_tanh() {
        let mut worst = 0.0f64;
        for i in -200_000..=200_000 {
            let x = i as f32 * 1e-4;
            let e = (f64::from(tanh_f32(x)) - f64::from(x).tanh()).abs();
            worst = worst.max(e);
        }
        assert!(worst < 1e-6, "max error {worst}");
        assert_eq!(tanh_f32(100.0), 1.0);
        assert_eq!(tanh_f32(-100.0), -1.0);
        assert_eq!(tanh_f32(0.0), 0.0);
    }

    #[test]
    fn bias_add_matches_broadcast_add_with_gradients() {
        let dev = candle_core::Device::Cpu;
        let x = candle_core::Var::new(&[[1.0f32, 2.0, 3.0], [4.0, 5.0, 6.0]], &dev).unwrap();
        let b = candle_core::Var::new(&[0.5f32, -1.0, 2.0], &dev).unwrap();
        let w = Tensor::new(&[[1.0f32, 2.0, 3.0], [-1.0, 0.5, 0.25]], &dev).unwrap();
        let ours = x.apply_op2(&b, BiasAdd).unwrap();
        let theirs = x.broadcast_add(&b).unwrap();
        assert_eq!(
            ours.to_vec2::<f32>().unwrap(),
            theirs.to_vec2::<f32>().unwrap()
        );
        let loss = |y: Tensor| (y * &w).unwrap().sum_all().unwrap();
        let g1 = loss(ours).backward().unwrap();
        let g2 = loss(theirs).backward().unwrap();
        for v in [x.as_tensor(), b.as_tensor()] {
            let a = g1
                .get(v)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let c = g2
                .get(v)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            assert_eq!(a, c);
        }
    }

    #[test]
    fn gradient_matches_the_analytic_derivative() {
        let dev = candle_core::Device::Cpu;
        let x = candle_core::Var::new(&[-2.0f32, -0.3, 0.0, 0.7, 3.0], &dev).unwrap();
        let y = fast_tanh(x.as_tensor()).unwrap().sum_all().unwrap();
        let g = y.backward().unwrap();
        let g: Vec<f32> = g.get(x.as_tensor()).unwrap().to_vec1().unwrap();
        for (gi, xi) in g.iter().zip([-2.0f64, -0.3, 0.0, 0.7, 3.0]) {
            let d = 1.0 - xi.tanh().powi(2);
            assert!((f64::from(*gi) - d).abs() < 1e-6, "{gi} vs {d}");
        }
    }
}
