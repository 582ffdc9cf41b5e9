//! Reading candle's CPU storage inside this crate's custom ops.

use candle_core::{CpuStorage, Layout, Result};

/// The elements of a contiguous tensor's storage as a slice, or an error
/// naming the op and the operand (`what`) when the storage is not of type
/// `T` or not contiguous.
pub(crate) fn contiguous<'a, T: candle_core::WithDType>(
    s: &'a CpuStorage,
    l: &Layout,
    op: &str,
    what: &str,
) -> Result<&'a [T]> {
    let data = s.as_slice::<T>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("{op}: {what} is not contiguous"),
    }
}
