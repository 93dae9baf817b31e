//! Kernels run with the widest vector instructions this CPU has: [`dispatch`] compiles a
//! [`Kernel`] for AVX-512 and AVX2 as well, and picks at run time. The portable build of the
//! same kernel (no SIMD assumptions, whatever the compiler targets by default) runs on every
//! other CPU, and wherever `BSSRDF_SIMD=portable` asks for it (`BSSRDF_SIMD=avx2` caps an
//! AVX-512 machine at AVX2), so each path can be checked and timed on one machine.

use std::sync::OnceLock;

/// A kernel body that [`dispatch`] compiles for several instruction sets.
pub trait Kernel {
    fn run(&mut self);
}

/// The instruction sets the pair kernels are compiled for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum InstructionSet {
    Portable,
    Avx2,
    Avx512,
}

impl InstructionSet {
    pub fn name(self) -> &'static str {
        match self {
            InstructionSet::Portable => "portable (no SIMD dispatch)",
            InstructionSet::Avx2 => "AVX2 + FMA",
            InstructionSet::Avx512 => "AVX-512 (F, VL, DQ, BW) + FMA",
        }
    }
}

/// The widest set this CPU has.
fn detected() -> InstructionSet {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512vl")
            && std::arch::is_x86_feature_detected!("avx512dq")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("fma")
        {
            return InstructionSet::Avx512;
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            return InstructionSet::Avx2;
        }
    }
    InstructionSet::Portable
}

/// The set the kernels run with: the widest this CPU has, capped by `BSSRDF_SIMD`
/// (`portable`, `avx2`), read once per process.
pub fn instruction_set() -> InstructionSet {
    static CHOSEN: OnceLock<InstructionSet> = OnceLock::new();
    *CHOSEN.get_or_init(|| {
        let cap = match std::env::var("BSSRDF_SIMD").as_deref() {
            Ok("portable") => InstructionSet::Portable,
            Ok("avx2") => InstructionSet::Avx2,
            _ => InstructionSet::Avx512,
        };
        detected().min(cap)
    })
}

/// Run `kernel` with the instructions [`instruction_set`] chose.
pub fn dispatch<K: Kernel>(kernel: &mut K) {
    #[cfg(target_arch = "x86_64")]
    match instruction_set() {
        // SAFETY: the features were detected (a cap only lowers the set).
        InstructionSet::Avx512 => return unsafe { run_avx512(kernel) },
        // SAFETY: as above.
        InstructionSet::Avx2 => return unsafe { run_avx2(kernel) },
        InstructionSet::Portable => {}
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

/// One line for benchmark output: the CPU's model and the instruction set the kernels use.
pub fn describe_cpu() -> String {
    let model = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string());
    let threads = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    format!("{model}, {threads} threads; pair kernels: {}", instruction_set().name())
}
