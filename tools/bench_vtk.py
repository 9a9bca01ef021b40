#!/usr/bin/env python3
"""VTK's CPU ray caster on the same volume and transfer function as volpaint's
PRE ray caster, for BENCHMARKS.md ("ray cast" section).

Input: a certainty volume as raw little-endian u16 (x fastest, 65535 = 1), as
written by `bench_render` in tests/raycast.rs (VOLPAINT_BENCH_OUT=dir ->
dir/certainty.raw) -- the very image volpaint's PRE mode samples. Transfer
function: volpaint's material ramp, opacity 0 at certainty <= lo rising
linearly to max_opacity at hi (per 1 mm, VTK's ScalarOpacityUnitDistance =
volpaint's reference step of one voxel at 1 mm spacing), one colour;
trilinear interpolation; Blinn-Phong (ambient 0.3, diffuse 0.7, specular
0.2, power 32) like volpaint's default shading (VTK's gradient is that of
the certainty, volpaint's that of the data: same cost class, not the same
picture). Camera: perspective, 30 degree field of view, orbiting the box
centre at 3 bounding radii (volpaint's bench view), elevation 20 degrees,
azimuth advancing each frame.

vtkFixedPointVolumeRayCastMapper with --threads threads (2), automatic
sample-distance adjustment off, image sample distance 1 (one ray per pixel),
sample distance = --step voxels (volpaint's default is 0.5, VTK's 1.0).

    pip install vtk  # 9.x
    python3 tools/bench_vtk.py --raw dir/certainty.raw --dims 256 256 256

Prints one line per opacity setting: `vtk <mapper> max_opacity <a> step <s>:
<sec> s/frame = <fps> fps ...; CPU <c> s/frame` (medians over --frames
frames after one warm-up frame; CPU = process time of all threads, which on
a shared machine measures the work where wall time also counts others).
"""

import argparse
import statistics
import sys
import time

import numpy as np


def build_volume(vtk, raw_path, dims, spacing_mm):
    from vtk.util import numpy_support

    data = np.fromfile(raw_path, dtype="<u2")
    n = dims[0] * dims[1] * dims[2]
    if data.size != n:
        sys.exit(f"{raw_path}: {data.size} voxels, expected {n} for dims {dims}")
    image = vtk.vtkImageData()
    image.SetDimensions(*dims)
    image.SetSpacing(*spacing_mm)
    image.SetOrigin(0.0, 0.0, 0.0)
    array = numpy_support.numpy_to_vtk(data, deep=True, array_type=vtk.VTK_UNSIGNED_SHORT)
    array.SetName("certainty")
    image.GetPointData().SetScalars(array)
    return image


def volume_property(vtk, lo, hi, max_opacity, colour):
    opacity = vtk.vtkPiecewiseFunction()
    opacity.AddPoint(0.0, 0.0)
    opacity.AddPoint(lo * 65535.0, 0.0)
    opacity.AddPoint(hi * 65535.0, max_opacity)
    opacity.AddPoint(65535.0, max_opacity)
    colours = vtk.vtkColorTransferFunction()
    colours.AddRGBPoint(0.0, *colour)
    colours.AddRGBPoint(65535.0, *colour)
    prop = vtk.vtkVolumeProperty()
    prop.SetScalarOpacity(opacity)
    prop.SetColor(colours)
    prop.SetScalarOpacityUnitDistance(1.0)
    prop.SetInterpolationTypeToLinear()
    prop.ShadeOn()
    prop.SetAmbient(0.3)
    prop.SetDiffuse(0.7)
    prop.SetSpecular(0.2)
    prop.SetSpecularPower(32.0)
    return prop


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--raw", required=True, help="u16 LE certainty volume, x fastest")
    ap.add_argument("--dims", type=int, nargs=3, default=[256, 256, 256])
    ap.add_argument("--spacing", type=float, nargs=3, default=[1.0, 1.0, 1.0])
    ap.add_argument("--size", type=int, default=512, help="frame side in pixels")
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--step", type=float, default=0.5, help="sample distance in voxels")
    ap.add_argument("--opacity", type=float, nargs="+", default=[0.05, 1.0])
    ap.add_argument("--ramp", type=float, nargs=2, default=[0.4, 0.8])
    ap.add_argument("--distance", type=float, default=3.0, help="eye distance in bounding radii")
    ap.add_argument("--gpu", action="store_true", help="also time vtkGPUVolumeRayCastMapper (OpenGL)")
    ap.add_argument("--png", help="write the last frame of each run here (prefix)")
    args = ap.parse_args()

    import vtk

    image = build_volume(vtk, args.raw, args.dims, args.spacing)
    box = np.array(args.dims, dtype=float) * np.array(args.spacing)
    centre = box / 2.0
    radius = float(np.linalg.norm(box)) / 2.0

    window = vtk.vtkRenderWindow()
    window.SetOffScreenRendering(1)
    window.SetSize(args.size, args.size)
    renderer = vtk.vtkRenderer()
    renderer.SetBackground(0.0, 0.0, 0.0)
    window.AddRenderer(renderer)

    mappers = ["fixed-point"] + (["gpu"] if args.gpu else [])
    print(f"vtk {vtk.vtkVersion.GetVTKVersion()}, {args.size}x{args.size}, dims {args.dims}, "
          f"{args.threads} threads, step {args.step} voxels", flush=True)
    for kind in mappers:
        for max_opacity in args.opacity:
            if kind == "fixed-point":
                mapper = vtk.vtkFixedPointVolumeRayCastMapper()
                mapper.SetNumberOfThreads(args.threads)
                mapper.SetImageSampleDistance(1.0)
                mapper.SetMinimumImageSampleDistance(1.0)
                mapper.SetMaximumImageSampleDistance(1.0)
                mapper.SetInteractiveSampleDistance(args.step * min(args.spacing))
            else:
                mapper = vtk.vtkGPUVolumeRayCastMapper()
            mapper.SetAutoAdjustSampleDistances(0)
            mapper.SetSampleDistance(args.step * min(args.spacing))
            mapper.SetInputData(image)
            volume = vtk.vtkVolume()
            volume.SetMapper(mapper)
            volume.SetProperty(volume_property(vtk, args.ramp[0], args.ramp[1], max_opacity, (1.0, 0.6, 0.3)))
            renderer.RemoveAllViewProps()
            renderer.AddVolume(volume)
            camera = renderer.GetActiveCamera()
            camera.SetViewAngle(30.0)
            camera.SetFocalPoint(*centre)
            camera.SetViewUp(0.0, 1.0, 0.0)
            camera.SetPosition(centre[0], centre[1], centre[2] + args.distance * radius)
            camera.Elevation(20.0)
            camera.OrthogonalizeViewUp()
            renderer.ResetCameraClippingRange()
            window.Render()  # warm-up: builds the gradient/min-max tables
            times = []
            cpu = []
            for _ in range(args.frames):
                camera.Azimuth(360.0 / args.frames)
                renderer.ResetCameraClippingRange()
                start = time.perf_counter()
                cpu0 = time.process_time()  # all threads of the process
                window.Render()
                times.append(time.perf_counter() - start)
                cpu.append(time.process_time() - cpu0)
            if args.png:
                grab = vtk.vtkWindowToImageFilter()
                grab.SetInput(window)
                grab.Update()
                writer = vtk.vtkPNGWriter()
                writer.SetFileName(f"{args.png}{kind}_{max_opacity}.png")
                writer.SetInputConnection(grab.GetOutputPort())
                writer.Write()
            sec = statistics.median(times)
            print(f"vtk {kind} max_opacity {max_opacity} step {args.step}: {sec:.3f} s/frame = {1.0 / sec:.2f} fps "
                  f"(min {min(times):.3f} s, {args.frames} frames); CPU {statistics.median(cpu):.2f} s/frame", flush=True)


if __name__ == "__main__":
    main()
