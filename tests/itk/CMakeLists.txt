# SPDX-License-Identifier: Apache-2.0
# ITK's own reader of the exported .tfm files, where Debian's ITK is installed
# (libinsighttoolkit5-dev; tests/python/test_recon_export.py skips with a message otherwise).
find_package(ITK 5 QUIET COMPONENTS ITKTransform ITKIOTransformBase ITKIOTransformInsightLegacy)
if(ITK_FOUND)
  include(${ITK_USE_FILE})
  add_executable(dpmt_itk_tfm_map itk_tfm_map.cpp)
  set_target_properties(dpmt_itk_tfm_map PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR}/tests)
  target_link_libraries(dpmt_itk_tfm_map PRIVATE ${ITK_LIBRARIES})
else()
  message(STATUS "ITK not found: the .tfm export is tested without ITK's reader (install libinsighttoolkit5-dev)")
endif()
