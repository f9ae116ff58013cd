// The installed package's smoke test: list the scenes of the server at argv[1] (host:port).
#include <nerfgrad/client.hpp>

#include <cstdio>

int main(int argc, char** argv) {
  nerfgrad::ClientOptions o;
  if (argc > 1) o.target = argv[1];
  o.timeout = 10.0;
  try {
    nerfgrad::Client c(o);
    for (const auto& s : c.list_scenes()) std::printf("%s %s\n", s.name.c_str(), s.version.c_str());
  } catch (const nerfgrad::Error& e) {
    std::fprintf(stderr, "%s: %s\n", nerfgrad::error_class(e), e.what());
    return 1;
  }
  return 0;
}
