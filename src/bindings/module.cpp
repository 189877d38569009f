// The one private extension module: each bind_*.cpp registers one header's API.
#include <nanobind/nanobind.h>

namespace nb = nanobind;

NB_MODULE(_core, m) {
    m.doc() = "pointsss numerical core (private: use the names exported by pointsss)";
}
