cmake_minimum_required(VERSION 3.24)
project(uno LANGUAGES CXX)

# UNO_WITH_CUDA: AUTO builds CUDA kernels when the installed torch has CUDA and nvcc is found,
# ON requires both, OFF never builds them. The decision never depends on a GPU being present.
set(UNO_WITH_CUDA "AUTO" CACHE STRING "Build CUDA kernels: AUTO, ON or OFF")
set_property(CACHE UNO_WITH_CUDA PROPERTY STRINGS AUTO ON OFF)
option(UNO_BUILD_CPP_BENCH "Build the C++ microbenchmarks in bench/cpp" OFF)
option(UNO_DEV_INPLACE "Plain CMake builds put _C next to uno_ext/__init__.py" ON)

set(CMAKE_POSITION_INDEPENDENT_CODE ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(Python 3.9 REQUIRED COMPONENTS Interpreter Development.Module)

# Ask the Python that builds us where torch and pybind11 live; this avoids TorchConfig.cmake's
# CUDA discovery, which fails on CPU-only wheels and varies between torch releases.
execute_process(
  COMMAND "${Python_EXECUTABLE}" -c
    "import os, torch, pybind11; print(os.path.dirname(torch.__file__)); print(torch.__version__.split('+')[0]); print(torch.version.cuda or ''); print(int(torch._C._GLIBCXX_USE_CXX11_ABI)); print(pybind11.get_cmake_dir())"
  OUTPUT_VARIABLE _uno_py_info
  OUTPUT_STRIP_TRAILING_WHITESPACE
  COMMAND_ERROR_IS_FATAL ANY)
string(REPLACE "\n" ";" _uno_py_info "${_uno_py_info}")
list(GET _uno_py_info 0 TORCH_DIR)
list(GET _uno_py_info 1 UNO_TORCH_VERSION)
list(GET _uno_py_info 2 UNO_TORCH_CUDA)
list(GET _uno_py_info 3 UNO_CXX11_ABI)
list(GET _uno_py_info 4 pybind11_DIR)
find_package(pybind11 CONFIG REQUIRED)
message(STATUS "uno: torch ${UNO_TORCH_VERSION} at ${TORCH_DIR} (CUDA '${UNO_TORCH_CUDA}')")

# C++17, unless the torch headers themselves need C++20 (torch >= 2.14).
if(UNO_TORCH_VERSION VERSION_GREATER_EQUAL 2.14)
  set(CMAKE_CXX_STANDARD 20)
else()
  set(CMAKE_CXX_STANDARD 17)
endif()
set(CMAKE_CXX_STANDARD_REQUIRED ON)

set(_uno_cuda OFF)
if(NOT UNO_WITH_CUDA STREQUAL "OFF")
  include(CheckLanguage)
  check_language(CUDA)
  if(UNO_TORCH_CUDA AND CMAKE_CUDA_COMPILER)
    set(_uno_cuda ON)
  elseif(UNO_WITH_CUDA STREQUAL "ON")
    message(FATAL_ERROR "UNO_WITH_CUDA=ON but torch has CUDA '${UNO_TORCH_CUDA}' and nvcc is '${CMAKE_CUDA_COMPILER}'")
  endif()
endif()
if(_uno_cuda)
  if(NOT DEFINED CMAKE_CUDA_ARCHITECTURES)
    if(DEFINED ENV{TORCH_CUDA_ARCH_LIST})
      # "8.0;9.0+PTX" -> "80;90"
      string(REPLACE " " ";" _archs "$ENV{TORCH_CUDA_ARCH_LIST}")
      set(CMAKE_CUDA_ARCHITECTURES "")
      foreach(_a IN LISTS _archs)
        string(REPLACE "+PTX" "" _a "${_a}")
        string(REPLACE "." "" _a "${_a}")
        list(APPEND CMAKE_CUDA_ARCHITECTURES "${_a}")
      endforeach()
    else()
      set(CMAKE_CUDA_ARCHITECTURES 90)
    endif()
  endif()
  set(CMAKE_CUDA_STANDARD ${CMAKE_CXX_STANDARD})
  enable_language(CUDA)
  message(STATUS "uno: building CUDA kernels for ${CMAKE_CUDA_ARCHITECTURES}")
endif()

set(TORCH_LIB_DIR "${TORCH_DIR}/lib")
find_library(UNO_TORCH_CPU torch_cpu PATHS "${TORCH_LIB_DIR}" NO_DEFAULT_PATH REQUIRED)
find_library(UNO_C10 c10 PATHS "${TORCH_LIB_DIR}" NO_DEFAULT_PATH REQUIRED)
# Link torch's own OpenMP runtime so only one libgomp is ever loaded.
find_library(UNO_TORCH_GOMP NAMES gomp libgomp.so.1 PATHS "${TORCH_LIB_DIR}" NO_DEFAULT_PATH)

file(GLOB UNO_CPU_SOURCES CONFIGURE_DEPENDS "${CMAKE_SOURCE_DIR}/csrc/*.cpp")
list(REMOVE_ITEM UNO_CPU_SOURCES "${CMAKE_SOURCE_DIR}/csrc/module.cpp")
set(UNO_SOURCES ${UNO_CPU_SOURCES})
if(_uno_cuda)
  file(GLOB UNO_CUDA_SOURCES CONFIGURE_DEPENDS "${CMAKE_SOURCE_DIR}/csrc/*.cu")
  list(APPEND UNO_SOURCES ${UNO_CUDA_SOURCES})
endif()

# The kernels as an object library: the Python module and the C++ benchmarks share them, and
# object files keep the TORCH_LIBRARY static registrars that a static archive would drop.
add_library(uno_kernels OBJECT ${UNO_SOURCES})
target_include_directories(uno_kernels PUBLIC
  "${CMAKE_SOURCE_DIR}/csrc" "${TORCH_DIR}/include" "${TORCH_DIR}/include/torch/csrc/api/include")
target_compile_definitions(uno_kernels PUBLIC
  _GLIBCXX_USE_CXX11_ABI=${UNO_CXX11_ABI}
  UNO_TORCH_VERSION="${UNO_TORCH_VERSION}"
  $<$<BOOL:${_uno_cuda}>:UNO_WITH_CUDA=1>)
# torch >= 2.13 headers use C++20 bit-field initializers that GCC accepts in C++17 with a warning.
target_compile_options(uno_kernels PUBLIC $<$<COMPILE_LANGUAGE:CXX>:-Wno-c++20-extensions>)
target_compile_options(uno_kernels PRIVATE
  # -ffp-contract=off: no fused multiply-adds where the target has them, so the CPU kernels' arithmetic is
  # their references' on any CPU (the tests compare some of them bit for bit).
  $<$<COMPILE_LANGUAGE:CXX>:-fopenmp -O3 -ffp-contract=off -Wall -Wno-unused-function>
  $<$<COMPILE_LANGUAGE:CUDA>:-O3 --expt-relaxed-constexpr --use_fast_math -lineinfo>)
set(UNO_LINK_LIBS ${UNO_TORCH_CPU} ${UNO_C10})
if(UNO_TORCH_GOMP)
  list(APPEND UNO_LINK_LIBS ${UNO_TORCH_GOMP})
endif()
if(_uno_cuda)
  find_library(UNO_TORCH_CUDA_LIB torch_cuda PATHS "${TORCH_LIB_DIR}" NO_DEFAULT_PATH REQUIRED)
  find_library(UNO_C10_CUDA c10_cuda PATHS "${TORCH_LIB_DIR}" NO_DEFAULT_PATH REQUIRED)
  find_package(CUDAToolkit REQUIRED)
  list(APPEND UNO_LINK_LIBS ${UNO_TORCH_CUDA_LIB} ${UNO_C10_CUDA} CUDA::cudart)
endif()
target_link_libraries(uno_kernels PUBLIC ${UNO_LINK_LIBS})

pybind11_add_module(_C MODULE NO_EXTRAS "${CMAKE_SOURCE_DIR}/csrc/module.cpp" $<TARGET_OBJECTS:uno_kernels>)
target_link_libraries(_C PRIVATE uno_kernels)
target_compile_definitions(_C PRIVATE $<$<BOOL:${_uno_cuda}>:UNO_WITH_CUDA=1>)

if(SKBUILD)
  install(TARGETS _C LIBRARY DESTINATION uno_ext)
elseif(UNO_DEV_INPLACE)
  # Plain CMake builds are developer builds: put the module next to uno_ext/__init__.py.
  set_target_properties(_C PROPERTIES LIBRARY_OUTPUT_DIRECTORY "${CMAKE_SOURCE_DIR}/uno_ext")
endif()

if(UNO_BUILD_CPP_BENCH)
  add_subdirectory(bench/cpp)
endif()
