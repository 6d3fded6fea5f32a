// What the pybind11 kernels share (transport/codec/entries_cpu.cpp and sections_cpu.cpp,
// udon_mesh/exchange/budget_cpu.cpp and bounds_cpu.cpp): pybind11, `Array` (exact dtype and layout: the caller
// converts), `check` of an array's length, and UDON_CLONES, an AVX2 clone of a function beside the default one
// where the compiler makes them. A JitExtension given PYBIND_KERNEL_HEADER (udon_common/jit.py) hashes this file
// with its source, so a change here rebuilds every kernel that includes it.
#pragma once

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <cstdint>
#include <stdexcept>
#include <string>

namespace py = pybind11;

#if defined(__x86_64__) && defined(__has_attribute)
#if __has_attribute(target_clones)
#define UDON_CLONES __attribute__((target_clones("avx2", "default")))
#endif
#endif
#ifndef UDON_CLONES
#define UDON_CLONES
#endif

template <typename T>
using Array = py::array_t<T, py::array::c_style>;

inline void check(const py::array& a, int64_t n, const char* what) {
  if (a.size() != n) throw std::invalid_argument(std::string(what) + " has the wrong length");
}
