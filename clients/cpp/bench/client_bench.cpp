// Timing loops of the C++ client, driven by bench/cpp_client.py (which also times the Python
// client on the same server and summarises both the same way).
//
//   nerfgrad_client_bench plan HOST:PORT SCENE STEPS      one Plan stream, STEPS lock-step ticks
//   nerfgrad_client_bench gradient HOST:PORT SCENE CALLS  unary single-point Gradient calls
//
// Prints one line per timed call: the call's wall time in seconds (after 50 untimed warm-up calls).
// The Plan stream sends the point robot's start state every tick (units: world units, units/s).
#include <nerfgrad/client.hpp>

#include <chrono>
#include <cstdio>
#include <string>
#include <vector>

int main(int argc, char** argv) {
  if (argc != 5) {
    std::fprintf(stderr, "usage: %s plan|gradient HOST:PORT SCENE N\n", argv[0]);
    return 2;
  }
  const std::string mode = argv[1], scene = argv[3];
  const long n = std::stol(argv[4]);
  nerfgrad::ClientOptions o;
  o.target = argv[2];
  nerfgrad::Client c(o);
  std::vector<double> t(static_cast<std::size_t>(n));
  using clock = std::chrono::steady_clock;
  try {
    if (mode == "plan") {
      const nerfgrad::Vec3 x{1.4, 0.0, 0.6}, v{0, 0, 0}, goal{-1.4, 0.0, 0.6};
      nerfgrad::PlanStream s = c.plan(scene, goal);
      for (int i = 0; i < 50; ++i) s.step(x, v);
      for (long i = 0; i < n; ++i) {
        const auto t0 = clock::now();
        s.step(x, v);
        t[i] = std::chrono::duration<double>(clock::now() - t0).count();
      }
      s.close();
    } else if (mode == "gradient") {
      const std::array<float, 3> p{0.1f, -0.2f, 0.3f};
      for (int i = 0; i < 50; ++i) c.gradient(scene, p);
      for (long i = 0; i < n; ++i) {
        const auto t0 = clock::now();
        c.gradient(scene, p);
        t[i] = std::chrono::duration<double>(clock::now() - t0).count();
      }
    } else {
      std::fprintf(stderr, "unknown mode %s\n", mode.c_str());
      return 2;
    }
  } catch (const nerfgrad::Error& e) {
    std::fprintf(stderr, "%s: %s\n", nerfgrad::error_class(e), e.what());
    return 1;
  }
  for (double s : t) std::printf("%.9f\n", s);
  return 0;
}
