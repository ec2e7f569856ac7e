// The Python module uno_ext._C. Importing it loads the kernels, whose static TORCH_LIBRARY
// registrars fill torch.ops.uno; it also reports how the library was built so uno_ext can refuse
// to run against a torch it was not built for.
#include <pybind11/pybind11.h>

PYBIND11_MODULE(_C, m) {
  m.doc() = "uno native ops (registered under torch.ops.uno)";
  m.attr("torch_version") = UNO_TORCH_VERSION;
#ifdef UNO_WITH_CUDA
  m.attr("with_cuda") = true;
#else
  m.attr("with_cuda") = false;
#endif
}
