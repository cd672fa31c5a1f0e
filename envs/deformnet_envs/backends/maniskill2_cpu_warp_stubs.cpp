// Linked into warp_maniskill's CUDA-less warp.so by deformnet_envs.backends.maniskill2_cpu.build_cpu_warp.
//
// mani-skill2 0.5.3's warp fork defines dense_volume_create_device / dense_volume_destroy_device only in
// native/dense_volume.cu, and warp.cpp's WP_DISABLE_CUDA stubs do not cover them, so a g++-only warp.so
// lacks both symbols and wp.init() fails ("undefined symbol: dense_volume_create_device") while binding
// them with ctypes. The CPU path never creates a device volume; if anything does, it stops loudly.
#include <cstdint>
#include <cstdio>
#include <cstdlib>

#if defined(_WIN32)
#define STUB_API extern "C" __declspec(dllexport)
#else
#define STUB_API extern "C" __attribute__((visibility("default")))
#endif

STUB_API uint64_t dense_volume_create_device(float*, uint64_t, uint64_t, uint64_t, int, const void*, const void*,
                                             const void*) {
    std::fprintf(stderr, "warp_maniskill (CPU build): dense_volume_create_device called, but this warp.so "
                         "has no CUDA\n");
    std::abort();
}

STUB_API void dense_volume_destroy_device(uint64_t) {
    std::fprintf(stderr, "warp_maniskill (CPU build): dense_volume_destroy_device called, but this warp.so "
                         "has no CUDA\n");
    std::abort();
}
