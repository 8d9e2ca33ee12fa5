/*
 * hide_avx512.so: run a process as if its CPU had no AVX-512 and no AMX.
 *
 * Why: the AVX2-only figures of BENCHMARKS.md compare facestream's AVX2+FMA path with
 * onnxruntime, and onnxruntime (MLAS), tract and the Rust standard library each pick
 * their code by asking the CPU (the CPUID instruction). On an AVX-512 CPU they all take
 * their AVX-512 code, so the baseline of an "AVX2 row" is not the baseline an AVX2-only
 * machine has. Loaded with LD_PRELOAD (scripts/as-avx2-cpu), this library makes CPUID
 * fault in the process (Linux's ARCH_SET_CPUID, on CPUs with the `cpuid_fault` flag),
 * answers each CPUID itself with the real answer minus the AVX-512 and AMX bits, and so
 * every library in the process, and every process it starts, takes its AVX2 code.
 *
 * What it does not change: the cores (their caches, clocks and execution units are the
 * real CPU's), and code that decided before it was loaded (glibc's own string functions;
 * the script hides AVX-512 from those with GLIBC_TUNABLES).
 *
 * It fails loudly (exit 97) when CPUID faulting is not available, so that a run never
 * silently measures the AVX-512 code it meant to hide.
 *
 * A program that sets its own SIGSEGV handler (Rust's standard library, LLVM, Python's
 * faulthandler) would take the faulting CPUIDs away from this one, so `sigaction` is
 * wrapped: for SIGSEGV the program's handler is recorded and called for every fault that
 * is not a CPUID, and this library's stays installed.
 */
#define _GNU_SOURCE
#include <asm/prctl.h>
#include <dlfcn.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <string.h>
#include <sys/syscall.h>
#include <ucontext.h>
#include <unistd.h>

#ifndef ARCH_SET_CPUID
#define ARCH_SET_CPUID 0x1012
#endif

/* The SIGSEGV handler the process had, or set after this library: faults that are not a
 * CPUID go to it. */
static struct sigaction previous;

typedef int (*sigaction_fn)(int, const struct sigaction *, struct sigaction *);

static sigaction_fn real_sigaction(void)
{
    static sigaction_fn real;
    if (!real) {
        real = (sigaction_fn)dlsym(RTLD_NEXT, "sigaction");
    }
    return real;
}

int sigaction(int sig, const struct sigaction *act, struct sigaction *old)
{
    if (sig != SIGSEGV) {
        return real_sigaction()(sig, act, old);
    }
    if (old) {
        *old = previous;
    }
    if (act) {
        previous = *act;
    }
    return 0;
}

static long cpuid_faulting(int faulting)
{
    /* ARCH_SET_CPUID's argument is "CPUID allowed": 0 makes it fault. */
    return syscall(SYS_arch_prctl, ARCH_SET_CPUID, faulting ? 0 : 1);
}

static void real_cpuid(uint32_t leaf, uint32_t sub, uint32_t r[4])
{
    __asm__ volatile("cpuid" : "=a"(r[0]), "=b"(r[1]), "=c"(r[2]), "=d"(r[3]) : "a"(leaf), "c"(sub));
}

#define BIT(n) (1u << (n))

static void hide(uint32_t leaf, uint32_t sub, uint32_t r[4])
{
    if (leaf == 7 && sub == 0) {
        /* EBX: AVX512F, DQ, IFMA, PF, ER, CD, BW, VL. */
        r[1] &= ~(BIT(16) | BIT(17) | BIT(21) | BIT(26) | BIT(27) | BIT(28) | BIT(30) | BIT(31));
        /* ECX: AVX512_VBMI, VBMI2, VNNI, BITALG, VPOPCNTDQ. */
        r[2] &= ~(BIT(1) | BIT(6) | BIT(11) | BIT(12) | BIT(14));
        /* EDX: 4VNNIW, 4FMAPS, VP2INTERSECT, AMX_BF16, AVX512_FP16, AMX_TILE, AMX_INT8. */
        r[3] &= ~(BIT(2) | BIT(3) | BIT(8) | BIT(22) | BIT(23) | BIT(24) | BIT(25));
    } else if (leaf == 7 && sub == 1) {
        /* EAX: AVX512_BF16, AMX_FP16; EDX: AMX_COMPLEX, AVX10. */
        r[0] &= ~(BIT(5) | BIT(21));
        r[3] &= ~(BIT(8) | BIT(19));
    } else if (leaf == 0xd && sub == 0) {
        /* The state the OS may enable: no opmask/ZMM (bits 5-7), no AMX tiles (17-18). */
        r[0] &= ~(BIT(5) | BIT(6) | BIT(7) | BIT(17) | BIT(18));
    } else if (leaf == 0x1d || leaf == 0x1e || leaf == 0x24) {
        /* AMX tile and AVX10 description leaves. */
        r[0] = r[1] = r[2] = r[3] = 0;
    }
}

static void on_segv(int sig, siginfo_t *info, void *context)
{
    ucontext_t *uc = context;
    greg_t *regs = uc->uc_mcontext.gregs;
    const unsigned char *ip = (const unsigned char *)regs[REG_RIP];
    /* A faulting CPUID is a general-protection fault (SI_KERNEL) at the instruction 0F A2. */
    if (info->si_code == SI_KERNEL && ip[0] == 0x0f && ip[1] == 0xa2) {
        uint32_t leaf = (uint32_t)regs[REG_RAX], sub = (uint32_t)regs[REG_RCX], r[4];
        cpuid_faulting(0);
        real_cpuid(leaf, sub, r);
        cpuid_faulting(1);
        hide(leaf, sub, r);
        regs[REG_RAX] = r[0];
        regs[REG_RBX] = r[1];
        regs[REG_RCX] = r[2];
        regs[REG_RDX] = r[3];
        regs[REG_RIP] += 2;
        return;
    }
    /* Not a CPUID: whatever handled SIGSEGV before handles it (by default, the crash). */
    if ((previous.sa_flags & SA_SIGINFO) && previous.sa_sigaction) {
        previous.sa_sigaction(sig, info, context);
    } else if (previous.sa_handler != SIG_DFL && previous.sa_handler != SIG_IGN) {
        previous.sa_handler(sig);
    } else {
        struct sigaction fatal;
        memset(&fatal, 0, sizeof fatal);
        fatal.sa_handler = SIG_DFL;
        real_sigaction()(SIGSEGV, &fatal, NULL); /* the instruction faults again, now fatally */
    }
}

__attribute__((constructor)) static void start_hiding(void)
{
    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sa.sa_sigaction = on_segv;
    sa.sa_flags = SA_SIGINFO;
    sigemptyset(&sa.sa_mask);
    if (!real_sigaction() || real_sigaction()(SIGSEGV, &sa, &previous) != 0 || cpuid_faulting(1) != 0) {
        perror("hide_avx512: CPUID faulting (arch_prctl ARCH_SET_CPUID) is not available here");
        _exit(97);
    }
}
