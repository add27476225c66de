# Builds libdiffmpc with cargo and installs either
# - the C package (plain CMake; offline by default: run `cargo fetch` once beforehand):
#   lib/libdiffmpc.so.X.Y.Z (+ .so.ABI and .so links), include/diffmpc.h,
#   lib/cmake/diffmpc/ (find_package(diffmpc CONFIG) -> diffmpc::diffmpc), lib/pkgconfig/diffmpc.pc;
# - or, under scikit-build-core (`pip install .`, pyproject.toml), the Python package's library:
#   diffmpc/libdiffmpc.so.ABI and diffmpc/include/diffmpc.h beside the Python sources.
# Either way the installed library is stripped of its debug info (target/release keeps it).
cmake_minimum_required(VERSION 3.16)

# One version, Cargo.toml's; the ABI number from the generated header (it is also the soname).
file(READ "${CMAKE_CURRENT_SOURCE_DIR}/Cargo.toml" _cargo_toml)
if(NOT _cargo_toml MATCHES "\nversion = \"([0-9]+)\\.([0-9]+)\\.([0-9]+)\"")
  message(FATAL_ERROR "cannot read the package version from Cargo.toml")
endif()
set(_version "${CMAKE_MATCH_1}.${CMAKE_MATCH_2}.${CMAKE_MATCH_3}")
file(STRINGS "${CMAKE_CURRENT_SOURCE_DIR}/include/diffmpc.h" _abi_line
     REGEX "^#define DMPC_ABI_VERSION [0-9]+$")
string(REGEX REPLACE "^#define DMPC_ABI_VERSION " "" DIFFMPC_ABI_VERSION "${_abi_line}")

project(diffmpc VERSION ${_version} LANGUAGES C)

find_program(CARGO cargo HINTS "$ENV{HOME}/.cargo/bin")
if(NOT CARGO)
  message(FATAL_ERROR "cargo not found: install Rust (https://rustup.rs) or set -DCARGO=/path/to/cargo")
endif()
# pip users expect a fresh clone to fetch its dependencies; the scripts fetch first and build
# offline.
if(SKBUILD)
  set(_offline_default OFF)
else()
  set(_offline_default ON)
endif()
option(DIFFMPC_CARGO_OFFLINE "build without network access (dependencies already fetched)"
       ${_offline_default})
set(DIFFMPC_CARGO_TARGET_DIR "${CMAKE_CURRENT_SOURCE_DIR}/target" CACHE PATH "cargo's target directory")

set(_cargo_args build --release --lib --locked)
if(DIFFMPC_CARGO_OFFLINE)
  list(APPEND _cargo_args --offline)
endif()
set(_built "${DIFFMPC_CARGO_TARGET_DIR}/release/libdiffmpc.so")
# Always run: cargo itself knows whether anything changed.
add_custom_target(diffmpc_cargo ALL
  COMMAND ${CMAKE_COMMAND} -E env "CARGO_TARGET_DIR=${DIFFMPC_CARGO_TARGET_DIR}" ${CARGO} ${_cargo_args}
  WORKING_DIRECTORY "${CMAKE_CURRENT_SOURCE_DIR}"
  BYPRODUCTS "${_built}"
  COMMENT "cargo build --release --lib (libdiffmpc.so.${DIFFMPC_ABI_VERSION})"
  USES_TERMINAL)

set(_real "libdiffmpc.so.${PROJECT_VERSION}")
set(_soname "libdiffmpc.so.${DIFFMPC_ABI_VERSION}")

# Release keeps line tables for profiling (Cargo.toml); the installed copy does not need them
# (21 MB -> a few MB). `strip --strip-debug` keeps the symbol table, so backtraces still name
# functions.
function(diffmpc_install_stripped relative_path)
  if(CMAKE_STRIP)
    install(CODE "
      set(_file \"\$ENV{DESTDIR}\${CMAKE_INSTALL_PREFIX}/${relative_path}\")
      execute_process(COMMAND \"${CMAKE_STRIP}\" --strip-debug \"\${_file}\" RESULT_VARIABLE _rc)
      if(NOT _rc EQUAL 0)
        message(FATAL_ERROR \"strip --strip-debug \${_file} failed\")
      endif()
    ")
  endif()
endfunction()

if(SKBUILD)
  # The Python package: the library under its soname (what the loader looks for) and the header.
  install(FILES "${_built}" DESTINATION diffmpc RENAME "${_soname}"
          PERMISSIONS OWNER_READ OWNER_WRITE OWNER_EXECUTE GROUP_READ GROUP_EXECUTE WORLD_READ WORLD_EXECUTE)
  diffmpc_install_stripped("diffmpc/${_soname}")
  install(FILES include/diffmpc.h DESTINATION diffmpc/include)
  return()
endif()

install(FILES "${_built}" DESTINATION lib RENAME "${_real}"
        PERMISSIONS OWNER_READ OWNER_WRITE OWNER_EXECUTE GROUP_READ GROUP_EXECUTE WORLD_READ WORLD_EXECUTE)
diffmpc_install_stripped("lib/${_real}")
install(CODE "
  set(_lib \"\$ENV{DESTDIR}\${CMAKE_INSTALL_PREFIX}/lib\")
  file(CREATE_LINK \"${_real}\" \"\${_lib}/${_soname}\" SYMBOLIC)
  file(CREATE_LINK \"${_soname}\" \"\${_lib}/libdiffmpc.so\" SYMBOLIC)
  message(STATUS \"Installing: \${_lib}/${_soname} -> ${_real}, libdiffmpc.so -> ${_soname}\")
")
install(FILES include/diffmpc.h DESTINATION include)

include(CMakePackageConfigHelpers)
set(DIFFMPC_LIBDIR lib)
set(DIFFMPC_INCLUDEDIR include)
configure_package_config_file(cmake/diffmpcConfig.cmake.in
  "${CMAKE_CURRENT_BINARY_DIR}/diffmpcConfig.cmake"
  INSTALL_DESTINATION lib/cmake/diffmpc
  PATH_VARS DIFFMPC_LIBDIR DIFFMPC_INCLUDEDIR)
# 0.x: SameMajorVersion accepts any 0.y; the soname (ABI number) is what guards binaries.
write_basic_package_version_file("${CMAKE_CURRENT_BINARY_DIR}/diffmpcConfigVersion.cmake"
  VERSION ${PROJECT_VERSION} COMPATIBILITY SameMajorVersion)
configure_file(cmake/diffmpc.pc.in "${CMAKE_CURRENT_BINARY_DIR}/diffmpc.pc" @ONLY)
install(FILES "${CMAKE_CURRENT_BINARY_DIR}/diffmpcConfig.cmake"
              "${CMAKE_CURRENT_BINARY_DIR}/diffmpcConfigVersion.cmake"
        DESTINATION lib/cmake/diffmpc)
install(FILES "${CMAKE_CURRENT_BINARY_DIR}/diffmpc.pc" DESTINATION lib/pkgconfig)
