//! Slices over the elements of contiguous CPU tensors, for the hand-written kernels of this
//! crate and of `pm-apr`.

use tch::Tensor;

/// A contiguous CPU tensor's elements as a slice (empty for an empty tensor, whose data
/// pointer may be null, which no slice may hold).
///
/// # Safety
/// `t` must be contiguous, on the CPU, of element type `T`, and outlive the slice.
pub unsafe fn host_slice<T>(t: &Tensor) -> &[T] {
    let n = t.numel();
    if n == 0 {
        return &[];
    }
    // SAFETY: guaranteed by the caller; numel elements of T start at data_ptr.
    unsafe { std::slice::from_raw_parts(t.data_ptr() as *const T, n) }
}

/// [`host_slice`], mutable.
///
/// # Safety
/// As [`host_slice`], and nothing else may alias `t`'s storage while the slice lives (e.g. a
/// freshly allocated output).
#[allow(clippy::mut_from_ref)]
pub unsafe fn host_slice_mut<T>(t: &Tensor) -> &mut [T] {
    let n = t.numel();
    if n == 0 {
        return &mut [];
    }
    // SAFETY: guaranteed by the caller.
    unsafe { std::slice::from_raw_parts_mut(t.data_ptr() as *mut T, n) }
}
