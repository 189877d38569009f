// The one private extension module: each bind_*.cpp registers one header's API.
#include <nanobind/nanobind.h>

namespace nb = nanobind;

void bind_profile(nb::module_ &m);
void bind_point_tree(nb::module_ &m);
void bind_integrator(nb::module_ &m);
void bind_ray_scene(nb::module_ &m);
void bind_profile_table(nb::module_ &m);
void bind_sample_elimination(nb::module_ &m);
void bind_random_walk(nb::module_ &m);
void bind_tabulated_profile(nb::module_ &m);

NB_MODULE(_core, m) {
    m.doc() = "pointsss numerical core (private: use the names exported by pointsss)";
    // Profiles held by module-level constants outlive the interpreter's last
    // collection; nanobind would report them as leaks at every exit.
    nb::set_leak_warnings(false);
    bind_tabulated_profile(m);  // before bind_profile: Profile.tabulated takes one
    bind_profile(m);
    bind_point_tree(m);
    bind_integrator(m);
    bind_ray_scene(m);
    bind_profile_table(m);
    bind_sample_elimination(m);
    bind_random_walk(m);
}
