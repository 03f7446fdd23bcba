//! Adam, dense (cameras, appearance, the MLP) and sparse (voxel grids: only the vertices a step
//! touched are updated, PyTorch's SparseAdam semantics with the global step's bias correction).
//!
//! The sparse form matters on a CPU: a 128³ two-channel grid has 4.2 M parameters, a step touches a
//! few percent of them, and a dense Adam sweep would cost more than the rays. Moments of untouched
//! vertices simply do not decay, which is what makes the update lazy. Learning-rate schedules and
//! gradient clipping are the trainer's business, not this module's.

use serde::{Deserialize, Serialize};

/// Adam hyper-parameters shared by every parameter group.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AdamParams {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl Default for AdamParams {
    fn default() -> Self {
        AdamParams { beta1: 0.9, beta2: 0.999, eps: 1e-8 }
    }
}

/// First and second moments of one parameter group plus its step count.
#[derive(Clone, Debug, PartialEq)]
pub struct AdamState<T> {
    pub m: Vec<T>,
    pub v: Vec<T>,
    pub t: u64,
}

impl<T: Copy + Default> AdamState<T> {
    pub fn new(n: usize) -> Self {
        AdamState { m: vec![T::default(); n], v: vec![T::default(); n], t: 0 }
    }
}

impl AdamState<f32> {
    /// Dense step over every parameter.
    pub fn step(&mut self, hp: &AdamParams, lr: f64, params: &mut [f32], grads: &[f32]) {
        self.t += 1;
        let (b1, b2) = (hp.beta1 as f32, hp.beta2 as f32);
        let bc1 = 1.0 - hp.beta1.powi(self.t.min(i32::MAX as u64) as i32);
        let bc2 = 1.0 - hp.beta2.powi(self.t.min(i32::MAX as u64) as i32);
        let step = (lr * bc2.sqrt() / bc1) as f32;
        let eps = (hp.eps * bc2.sqrt()) as f32;
        for i in 0..params.len() {
            let g = grads[i];
            let m = b1 * self.m[i] + (1.0 - b1) * g;
            let v = b2 * self.v[i] + (1.0 - b2) * g * g;
            self.m[i] = m;
            self.v[i] = v;
            params[i] -= step * m / (v.sqrt() + eps);
        }
    }

    /// Sparse step: only the parameters listed in `touched` (indices into params) change.
    pub fn step_sparse(&mut self, hp: &AdamParams, lr: f64, params: &mut [f32], grads: &[f32], touched: &[u32]) {
        self.step_sparse_channels(hp, &[lr], params, grads, touched);
    }

    /// `step_sparse` for parameters interleaved in channels (a grid's vertices): parameter i takes
    /// the learning rate `channel_lr[i % channel_lr.len()]`.
    pub fn step_sparse_channels(
        &mut self,
        hp: &AdamParams,
        channel_lr: &[f64],
        params: &mut [f32],
        grads: &[f32],
        touched: &[u32],
    ) {
        let sizes = self.next_sparse_step(hp, channel_lr);
        let n_ch = sizes.steps.len().max(1);
        for &i in touched {
            let i = i as usize;
            sizes.update(&mut params[i], &mut self.m[i], &mut self.v[i], grads[i], i % n_ch);
        }
    }

    /// Count one more step and return its bias-corrected step sizes, one per channel: what a sparse
    /// step applies to each touched parameter (`SparseStepSizes::update`). For callers that walk
    /// the touched parameters themselves, such as the grid's parallel update over slabs.
    pub fn next_sparse_step(&mut self, hp: &AdamParams, channel_lr: &[f64]) -> SparseStepSizes {
        self.t += 1;
        let bc1 = 1.0 - hp.beta1.powi(self.t.min(i32::MAX as u64) as i32);
        let bc2 = 1.0 - hp.beta2.powi(self.t.min(i32::MAX as u64) as i32);
        SparseStepSizes {
            beta1: hp.beta1 as f32,
            beta2: hp.beta2 as f32,
            steps: channel_lr.iter().map(|lr| (lr * bc2.sqrt() / bc1) as f32).collect(),
            eps: (hp.eps * bc2.sqrt()) as f32,
        }
    }
}

/// One sparse Adam step's constants, in f32 with the bias correction folded into the step size
/// and ε (the form the GPU kernel uses too).
#[derive(Clone, Debug, PartialEq)]
pub struct SparseStepSizes {
    pub beta1: f32,
    pub beta2: f32,
    /// Step size per channel.
    pub steps: Vec<f32>,
    pub eps: f32,
}

impl SparseStepSizes {
    /// Adam's update of one parameter with gradient `g`, in channel `channel`.
    #[inline]
    pub fn update(&self, param: &mut f32, m: &mut f32, v: &mut f32, g: f32, channel: usize) {
        let (b1, b2) = (self.beta1, self.beta2);
        let m_new = b1 * *m + (1.0 - b1) * g;
        let v_new = b2 * *v + (1.0 - b2) * g * g;
        *m = m_new;
        *v = v_new;
        *param -= self.steps[channel] * m_new / (v_new.sqrt() + self.eps);
    }
}

impl AdamState<f64> {
    /// Dense step in f64 (camera and appearance parameters: few, and precision is cheap there).
    pub fn step(&mut self, hp: &AdamParams, lr: &[f64], params: &mut [f64], grads: &[f64]) {
        self.t += 1;
        let bc1 = 1.0 - hp.beta1.powi(self.t.min(i32::MAX as u64) as i32);
        let bc2 = 1.0 - hp.beta2.powi(self.t.min(i32::MAX as u64) as i32);
        for i in 0..params.len() {
            let g = grads[i];
            self.m[i] = hp.beta1 * self.m[i] + (1.0 - hp.beta1) * g;
            self.v[i] = hp.beta2 * self.v[i] + (1.0 - hp.beta2) * g * g;
            let mh = self.m[i] / bc1;
            let vh = self.v[i] / bc2;
            params[i] -= lr[i] * mh / (vh.sqrt() + hp.eps);
        }
    }
}

/// Scale a gradient so its L2 norm is at most `max_norm`; returns the norm before clipping.
pub fn clip_norm_f32(grads: &mut [f32], indices: Option<&[u32]>, max_norm: f64) -> f64 {
    let norm = match indices {
        Some(ix) => ix.iter().map(|&i| (grads[i as usize] as f64).powi(2)).sum::<f64>().sqrt(),
        None => grads.iter().map(|&g| (g as f64).powi(2)).sum::<f64>().sqrt(),
    };
    if norm > max_norm && norm.is_finite() {
        let k = (max_norm / norm) as f32;
        match indices {
            Some(ix) => ix.iter().for_each(|&i| grads[i as usize] *= k),
            None => grads.iter_mut().for_each(|g| *g *= k),
        }
    }
    norm
}

/// f64 version of `clip_norm_f32` for the camera group.
pub fn clip_norm_f64(grads: &mut [f64], max_norm: f64) -> f64 {
    let norm = grads.iter().map(|g| g * g).sum::<f64>().sqrt();
    if norm > max_norm && norm.is_finite() {
        let k = max_norm / norm;
        grads.iter_mut().for_each(|g| *g *= k);
    }
    norm
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adam_minimises_a_quadratic() {
        let hp = AdamParams::default();
        let mut p = vec![3.0f32, -2.0];
        let mut st = AdamState::<f32>::new(2);
        for _ in 0..2000 {
            let g: Vec<f32> = p.iter().map(|x| 2.0 * x).collect();
            st.step(&hp, 0.05, &mut p, &g);
        }
        assert!(p.iter().all(|x| x.abs() < 1e-2), "{p:?}");
        // The first step moves each parameter by lr (Adam's bias-corrected unit step).
        let mut q = vec![1.0f32];
        let mut st = AdamState::<f32>::new(1);
        st.step(&hp, 0.1, &mut q, &[123.0]);
        assert!((q[0] - 0.9).abs() < 1e-5);
    }
}
