// SPDX-License-Identifier: MIT OR Apache-2.0
// 64-bit two's-complement accumulation into a pair of uint words using only 32-bit atomics.
// Adding v = (hi, lo) modulo 2^64: add lo, detect the unsigned carry from the returned old
// value, then add hi + carry. Exact and order-independent, so GPU sums are deterministic.
// Needs a `uint name[]` buffer in scope; used as ACC64_ADD(buffer, index_of_lo_word, value).
#define ACC64_ADD(BUF, IDX, VAL)                                   \
    {                                                              \
        int v_ = (VAL);                                            \
        uint lo_ = uint(v_);                                       \
        uint hi_ = v_ < 0 ? 0xFFFFFFFFu : 0u;                      \
        if (lo_ != 0u) {                                           \
            uint old_ = atomicAdd(BUF[(IDX)], lo_);                \
            hi_ += (old_ + lo_ < old_) ? 1u : 0u;                  \
        }                                                          \
        if (hi_ != 0u) atomicAdd(BUF[(IDX) + 1u], hi_);            \
    }
