// SPDX-License-Identifier: Apache-2.0
// Test tool (built when Debian's ITK, libinsighttoolkit5-dev, is installed): reads an ITK
// transform file with ITK's own reader and maps points with it, as NiftyMIC (SimpleITK) would.
//   dpmt_itk_tfm_map FILE.tfm < points      (one "x y z" per line)
// Prints the transform's class name, then one mapped "x y z" per input point.
#include <cstdio>
#include <iostream>

#include <itkEuler3DTransform.h>
#include <itkTransformFactory.h>
#include <itkTransformFileReader.h>

int main(int argc, char** argv) {
  if (argc != 2) {
    std::fprintf(stderr, "usage: dpmt_itk_tfm_map FILE.tfm < points\n");
    return 2;
  }
  using Reader = itk::TransformFileReaderTemplate<double>;
  auto reader = Reader::New();
  reader->SetFileName(argv[1]);
  try {
    reader->Update();
  } catch (const itk::ExceptionObject& e) {
    std::fprintf(stderr, "error: %s\n", e.GetDescription());
    return 1;
  }
  const auto* list = reader->GetTransformList();
  if (list->size() != 1) {
    std::fprintf(stderr, "error: %zu transforms in the file, expected 1\n", list->size());
    return 1;
  }
  using Euler = itk::Euler3DTransform<double>;
  const auto* t = dynamic_cast<const Euler*>(list->front().GetPointer());
  if (!t) {
    std::fprintf(stderr, "error: the transform is a %s, not an Euler3DTransform\n", list->front()->GetNameOfClass());
    return 1;
  }
  std::printf("%s\n", t->GetNameOfClass());
  Euler::InputPointType p;
  while (std::cin >> p[0] >> p[1] >> p[2]) {
    const auto q = t->TransformPoint(p);
    std::printf("%.12g %.12g %.12g\n", q[0], q[1], q[2]);
  }
  return 0;
}
