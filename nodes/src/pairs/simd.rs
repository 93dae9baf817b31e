//! Kernels run with the widest vector instructions this CPU has: [`dispatch`] compiles a
//! [`Kernel`] for AVX-512 and AVX2 as well, and picks at run time.

/// A kernel body that [`dispatch`] compiles for several instruction sets.
pub trait Kernel {
    fn run(&mut self);
}

/// Run `kernel` with the widest vector instructions this CPU has.
pub fn dispatch<K: Kernel>(kernel: &mut K) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512vl")
            && std::arch::is_x86_feature_detected!("avx512dq")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the features were just detected.
            unsafe { run_avx512(kernel) };
            return;
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: the features were just detected.
            unsafe { run_avx2(kernel) };
            return;
        }
    }
    kernel.run()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,avx2,fma,bmi1,bmi2,popcnt,lzcnt")]
unsafe fn run_avx512<K: Kernel>(kernel: &mut K) {
    kernel.run()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,bmi1,bmi2,popcnt,lzcnt")]
unsafe fn run_avx2<K: Kernel>(kernel: &mut K) {
    kernel.run()
}
