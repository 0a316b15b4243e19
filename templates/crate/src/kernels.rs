//! Calling CasADi-generated functions safely: one work-array set per solver, no globals.

/// A CasADi-generated evaluation function (`int f(const double**, double**, casadi_int*,
/// double*, int)`).
pub type CasadiFn = unsafe extern "C" fn(
    arg: *mut *const f64,
    res: *mut *mut f64,
    iw: *mut i64,
    w: *mut f64,
    mem: i32,
) -> i32;
/// The matching `_work` function reporting the work-array sizes.
pub type WorkFn = unsafe extern "C" fn(
    sz_arg: *mut i64,
    sz_res: *mut i64,
    sz_iw: *mut i64,
    sz_w: *mut i64,
) -> i32;

/// Work arrays large enough for every kernel in a set; allocated once.
pub struct Workspace {
    arg: Vec<*const f64>,
    res: Vec<*mut f64>,
    iw: Vec<i64>,
    w: Vec<f64>,
}

// SAFETY: the pointer arrays are scratch space, filled immediately before each call and never
// dereferenced by Rust; a Workspace moved to another thread carries no borrowed data.
unsafe impl Send for Workspace {}

/// Spare bytes left unused after every per-thread buffer, so that no two threads' buffers
/// (consecutive heap blocks) share a cache line (false sharing costs more than the work).
pub const SPARE_BYTES: usize = 128;

/// `v` with [`SPARE_BYTES`] of unused capacity after its elements.
pub fn padded<T>(mut v: Vec<T>) -> Vec<T> {
    v.reserve_exact(SPARE_BYTES.div_ceil(std::mem::size_of::<T>().max(1)));
    v
}

impl Workspace {
    /// Size the work arrays for all `kernels` (the maximum of their needs).
    pub fn new(kernels: &[(CasadiFn, WorkFn)]) -> Workspace {
        let (mut a, mut r, mut i, mut w) = (0usize, 0usize, 0usize, 0usize);
        for &(_, work) in kernels {
            let (mut sa, mut sr, mut si, mut sw) = (0i64, 0i64, 0i64, 0i64);
            // SAFETY: the generated `_work` functions only write the four sizes.
            unsafe { work(&mut sa, &mut sr, &mut si, &mut sw) };
            a = a.max(sa.max(0) as usize);
            r = r.max(sr.max(0) as usize);
            i = i.max(si.max(0) as usize);
            w = w.max(sw.max(0) as usize);
        }
        Workspace {
            arg: padded(vec![std::ptr::null(); a.max(1)]),
            res: padded(vec![std::ptr::null_mut(); r.max(1)]),
            iw: padded(vec![0; i.max(1)]),
            w: padded(vec![0.0; w.max(1)]),
        }
    }

    /// Evaluate `f` on the inputs, writing the outputs. Every slice must have exactly the
    /// length of the kernel's argument (the callers use fixed-size arrays from the layout).
    #[inline]
    pub fn eval<const NI: usize, const NR: usize>(
        &mut self,
        f: CasadiFn,
        inputs: [&[f64]; NI],
        outputs: [&mut [f64]; NR],
    ) {
        for (slot, x) in self.arg.iter_mut().zip(inputs.iter()) {
            *slot = x.as_ptr();
        }
        for (slot, y) in self.res.iter_mut().zip(outputs) {
            *slot = y.as_mut_ptr();
        }
        // SAFETY: arg/res hold valid pointers to buffers of the kernel's declared sizes (fixed
        // by the layout), and the work arrays were sized by the kernels' own `_work` functions.
        unsafe {
            f(
                self.arg.as_mut_ptr(),
                self.res.as_mut_ptr(),
                self.iw.as_mut_ptr(),
                self.w.as_mut_ptr(),
                0,
            );
        }
    }
}
