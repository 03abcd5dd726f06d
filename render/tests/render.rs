//! The renderer on a real wgpu device (Mesa's lavapipe where there is no
//! GPU): projected positions, lighting, depth, determinism, bad input.

use render::{
    AMBIENT, BACKGROUND_RGB, BackendChoice, Camera, Geom, HEADLIGHT_DIFFUSE, RenderError, Renderer,
    SUN_DIFFUSE, Scene, Shape, TO_SUN,
};

const SIZE: u32 = 128;
const IDENTITY: [f32; 9] = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];

/// Looks down -z from z = 5, +y up in the image, 60 degrees vertical field.
fn top_camera() -> Camera {
    Camera {
        pos: [0.0, 0.0, 5.0],
        forward: [0.0, 0.0, -1.0],
        up: [0.0, 1.0, 0.0],
        fovy_deg: 60.0,
        znear: 0.1,
        zfar: 20.0,
    }
}

fn geom(shape: Shape, size: [f32; 3], pos: [f32; 3], rgba: [f32; 4]) -> Geom {
    Geom {
        shape,
        size,
        pos,
        mat: IDENTITY,
        rgba,
    }
}

fn scene(geoms: Vec<Geom>) -> Scene {
    Scene {
        geoms,
        camera: Some(top_camera()),
    }
}

fn render(renderer: &mut Renderer, scene: &Scene) -> Vec<u8> {
    let mut out = vec![0u8; (renderer.width() * renderer.height() * 3) as usize];
    renderer.render(scene, &mut out).expect("render");
    out
}

fn pixel(frame: &[u8], width: u32, x: u32, y: u32) -> [u8; 3] {
    let i = ((y * width + x) * 3) as usize;
    [frame[i], frame[i + 1], frame[i + 2]]
}

/// Where the world point (x, y, 0) lands for `top_camera` at SIZE x SIZE:
/// (column, row), row 0 at the top.
fn project(x: f32, y: f32) -> (u32, u32) {
    let focal = 1.0 / 30f32.to_radians().tan();
    let (ndc_x, ndc_y) = (focal * x / 5.0, focal * y / 5.0);
    let size = SIZE as f32;
    (
        ((ndc_x + 1.0) * 0.5 * size) as u32,
        ((1.0 - ndc_y) * 0.5 * size) as u32,
    )
}

/// The colour the shader gives a surface of colour `rgb` facing `normal`
/// (unit) under `top_camera`.
fn shaded(rgb: [f32; 3], normal: [f32; 3]) -> [u8; 3] {
    let to_headlight = [0.0, 0.0, 1.0];
    let length = TO_SUN.iter().map(|x| x * x).sum::<f32>().sqrt();
    let dot = |a: [f32; 3], b: [f32; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let light = AMBIENT
        + HEADLIGHT_DIFFUSE * dot(normal, to_headlight).max(0.0)
        + SUN_DIFFUSE * dot(normal, TO_SUN.map(|x| x / length)).max(0.0);
    rgb.map(|c| ((c * light).min(1.0) * 255.0).round() as u8)
}

fn assert_close(got: [u8; 3], expected: [u8; 3], what: &str) {
    assert_within(got, expected, 2, what);
}

fn assert_within(got: [u8; 3], expected: [u8; 3], tolerance: i32, what: &str) {
    let close = got
        .iter()
        .zip(expected)
        .all(|(&g, e)| (i32::from(g) - i32::from(e)).abs() <= tolerance);
    assert!(close, "{what}: got {got:?}, expected {expected:?}");
}

/// An actor may build its renderer on one thread and use it on another.
#[test]
fn renderer_moves_between_threads() {
    fn assert_send<T: Send>() {}
    assert_send::<Renderer>();
    let mut renderer = Renderer::new(32, 32).unwrap();
    let scene = render::bench::synthetic_scene(0.2);
    let here = render(&mut renderer, &scene);
    let there = std::thread::spawn(move || render(&mut renderer, &scene))
        .join()
        .unwrap();
    assert_eq!(here, there);
}

#[test]
fn background_and_lit_geoms_land_where_they_project() {
    let mut renderer = Renderer::new(SIZE, SIZE).unwrap();
    assert!(!renderer.adapter_info().is_empty());
    let red = [0.5, 0.1, 0.1, 1.0];
    let green = [0.1, 0.5, 0.1, 1.0];
    let frame = render(
        &mut renderer,
        &scene(vec![
            geom(Shape::Box, [0.3, 0.3, 0.3], [1.0, 0.0, 0.0], red),
            geom(Shape::Box, [0.3, 0.3, 0.3], [0.0, 1.0, 0.0], green),
        ]),
    );
    // The boxes' top faces face the camera: normal +z.
    let (x, y) = project(1.0, 0.0);
    assert_close(
        pixel(&frame, SIZE, x, y),
        shaded([0.5, 0.1, 0.1], [0.0, 0.0, 1.0]),
        "red box at +x (right of centre)",
    );
    let (x, y) = project(0.0, 1.0);
    assert!(y < SIZE / 2, "+y is up in the image");
    assert_close(
        pixel(&frame, SIZE, x, y),
        shaded([0.1, 0.5, 0.1], [0.0, 0.0, 1.0]),
        "green box at +y (above centre)",
    );
    // Mirror positions, the centre and the corners show the background.
    for (x, y) in [
        project(-1.0, 0.0),
        project(0.0, -1.0),
        (SIZE / 2, SIZE / 2),
        (0, 0),
        (SIZE - 1, SIZE - 1),
    ] {
        assert_eq!(pixel(&frame, SIZE, x, y), BACKGROUND_RGB, "at ({x}, {y})");
    }
}

#[test]
fn moving_a_geom_moves_its_pixels_and_nothing_else() {
    let mut renderer = Renderer::new(SIZE, SIZE).unwrap();
    let blue = [0.2, 0.3, 0.9, 1.0];
    let floor = geom(
        Shape::Plane,
        [0.0, 0.0, 0.1],
        [0.0, 0.0, -1.0],
        [0.4, 0.4, 0.4, 1.0],
    );
    let at = |x: f32| {
        scene(vec![
            floor,
            geom(Shape::Sphere, [0.3, 0.0, 0.0], [x, 0.0, 0.0], blue),
        ])
    };
    let left = render(&mut renderer, &at(-1.0));
    let right = render(&mut renderer, &at(1.0));
    let (lx, ly) = project(-1.0, 0.0);
    let (rx, ry) = project(1.0, 0.0);
    let floor_colour = pixel(&left, SIZE, 0, 0);
    assert_ne!(
        floor_colour, BACKGROUND_RGB,
        "the large plane fills the view"
    );
    assert_ne!(pixel(&left, SIZE, lx, ly), floor_colour);
    assert_eq!(pixel(&left, SIZE, rx, ry), floor_colour);
    assert_eq!(pixel(&right, SIZE, lx, ly), floor_colour);
    assert_ne!(pixel(&right, SIZE, rx, ry), floor_colour);
    // Pixels far from both positions are the same in both frames.
    let (tx, ty) = project(0.0, 1.5);
    assert_eq!(pixel(&left, SIZE, tx, ty), pixel(&right, SIZE, tx, ty));
    let changed = left
        .chunks(3)
        .zip(right.chunks(3))
        .filter(|(a, b)| a != b)
        .count();
    // Two discs of radius ~0.3 m at 5 m: roughly 2 * pi * 6.6^2 pixels.
    assert!((150..600).contains(&changed), "{changed} pixels changed");
}

#[test]
fn near_geoms_hide_far_ones_whatever_the_draw_order() {
    let mut renderer = Renderer::new(SIZE, SIZE).unwrap();
    let near = geom(
        Shape::Box,
        [0.3, 0.3, 0.3],
        [0.0, 0.0, 1.0],
        [0.1, 0.1, 0.8, 1.0],
    );
    let far = geom(
        Shape::Box,
        [0.8, 0.8, 0.3],
        [0.0, 0.0, -1.0],
        [0.8, 0.1, 0.1, 1.0],
    );
    // Different shapes are drawn in different batches: a far sphere too.
    let far_sphere = geom(
        Shape::Sphere,
        [0.5, 0.0, 0.0],
        [0.0, 0.0, 0.0],
        [0.1, 0.8, 0.1, 1.0],
    );
    let first = render(&mut renderer, &scene(vec![near, far, far_sphere]));
    let second = render(&mut renderer, &scene(vec![far_sphere, far, near]));
    assert_eq!(first, second);
    let centre = pixel(&first, SIZE, SIZE / 2, SIZE / 2);
    assert_close(
        centre,
        shaded([0.1, 0.1, 0.8], [0.0, 0.0, 1.0]),
        "near box in front",
    );
    // Beyond the sphere, the far box shows.
    let (x, y) = project(0.7, 0.7);
    assert_close(
        pixel(&first, SIZE, x, y),
        shaded([0.8, 0.1, 0.1], [0.0, 0.0, 1.0]),
        "far box around",
    );
}

#[test]
fn the_same_scene_gives_the_same_bytes() {
    let scene = render::bench::synthetic_scene(0.7);
    let mut renderer = Renderer::new(SIZE, SIZE).unwrap();
    let first = render(&mut renderer, &scene);
    let other = render(&mut renderer, &render::bench::synthetic_scene(0.1));
    let second = render(&mut renderer, &scene);
    assert_eq!(first, second);
    assert_ne!(first, other);
    let mut fresh = Renderer::new(SIZE, SIZE).unwrap();
    assert_eq!(render(&mut fresh, &scene), first);
    // The synthetic Jaco-like view shows more than a handful of colours.
    let mut colours: Vec<&[u8]> = first.chunks(3).collect();
    colours.sort();
    colours.dedup();
    assert!(colours.len() > 20, "{} distinct colours", colours.len());
}

#[test]
fn every_shape_is_drawn_and_oriented() {
    let mut renderer = Renderer::new(SIZE, SIZE).unwrap();
    let colour = [0.6, 0.6, 0.2, 1.0];
    // Capsule along world x (local z turned onto x by a quarter turn about y).
    let about_y = [0.0, 0.0, 1.0, 0.0, 1.0, 0.0, -1.0, 0.0, 0.0];
    let mut capsule = geom(Shape::Capsule, [0.15, 0.4, 0.0], [0.0, 1.2, 0.0], colour);
    capsule.mat = about_y;
    let shapes = [
        geom(Shape::Sphere, [0.3, 0.0, 0.0], [-1.2, 0.0, 0.0], colour),
        geom(Shape::Ellipsoid, [0.4, 0.2, 0.2], [0.0, 0.0, 0.0], colour),
        geom(Shape::Cylinder, [0.3, 0.3, 0.0], [1.2, 0.0, 0.0], colour),
        geom(Shape::Box, [0.3, 0.3, 0.3], [-1.2, -1.2, 0.0], colour),
        geom(Shape::Plane, [0.3, 0.3, 0.0], [1.2, -1.2, 0.0], colour),
        capsule,
    ];
    let frame = render(&mut renderer, &scene(shapes.to_vec()));
    for shape in &shapes {
        let (x, y) = project(shape.pos[0], shape.pos[1]);
        // Flat faces (box, plane, cylinder cap) have exactly the face
        // normal; round ones interpolate the light between facet vertices.
        let flat = matches!(shape.shape, Shape::Box | Shape::Plane | Shape::Cylinder);
        assert_within(
            pixel(&frame, SIZE, x, y),
            shaded([0.6, 0.6, 0.2], [0.0, 0.0, 1.0]),
            if flat { 2 } else { 16 },
            &format!("{:?} centre", shape.shape),
        );
    }
    // The capsule reaches 0.55 m along x from its centre, not along y.
    let (x, y) = project(0.5, 1.2);
    assert_ne!(pixel(&frame, SIZE, x, y), BACKGROUND_RGB, "capsule cap");
    let (x, y) = project(0.0, 1.5);
    assert_eq!(
        pixel(&frame, SIZE, x, y),
        BACKGROUND_RGB,
        "beside the capsule"
    );
    // The ellipsoid is wider in x than in y.
    let (x, y) = project(0.35, 0.0);
    assert_ne!(
        pixel(&frame, SIZE, x, y),
        BACKGROUND_RGB,
        "ellipsoid along x"
    );
    let (x, y) = project(0.0, 0.3);
    assert_eq!(
        pixel(&frame, SIZE, x, y),
        BACKGROUND_RGB,
        "ellipsoid along y"
    );
}

#[test]
fn planes_are_one_sided_and_colour_alpha_zero_is_skipped() {
    let mut renderer = Renderer::new(SIZE, SIZE).unwrap();
    let mut upside_down = geom(Shape::Plane, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.9; 4]);
    // Half a turn about x: the plane faces -z, away from the camera.
    upside_down.mat = [1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0];
    let hidden = geom(Shape::Box, [1.0; 3], [0.0; 3], [0.9, 0.9, 0.9, 0.0]);
    let frame = render(&mut renderer, &scene(vec![upside_down, hidden]));
    assert!(frame.chunks(3).all(|p| p == BACKGROUND_RGB));
}

#[test]
fn more_geoms_than_the_initial_buffer_holds() {
    let mut renderer = Renderer::new(SIZE, SIZE).unwrap();
    let mut geoms: Vec<Geom> = (0..1000)
        .map(|i| {
            let (x, y) = ((i % 40) as f32 * 0.08 - 1.6, (i / 40) as f32 * 0.08 - 1.0);
            geom(
                Shape::Sphere,
                [0.02, 0.0, 0.0],
                [x, y, 0.0],
                [0.3, 0.3, 0.3, 1.0],
            )
        })
        .collect();
    let last = geom(
        Shape::Box,
        [0.2, 0.2, 0.2],
        [1.5, 1.5, 0.5],
        [0.9, 0.2, 0.2, 1.0],
    );
    geoms.push(last);
    let frame = render(&mut renderer, &scene(geoms));
    let (x, y) = project(1.5 * 5.0 / 4.3, 1.5 * 5.0 / 4.3);
    assert_close(
        pixel(&frame, SIZE, x, y),
        shaded([0.9, 0.2, 0.2], [0.0, 0.0, 1.0]),
        "the 1001st geom",
    );
}

#[test]
fn non_square_frames_and_the_default_camera() {
    let mut renderer = Renderer::new(96, 64).unwrap();
    assert_eq!((renderer.width(), renderer.height()), (96, 64));
    let frame = render(
        &mut renderer,
        &Scene {
            geoms: vec![geom(
                Shape::Sphere,
                [0.2, 0.0, 0.0],
                [0.0; 3],
                [0.9, 0.9, 0.1, 1.0],
            )],
            camera: None,
        },
    );
    // The default camera looks at the origin.
    assert_ne!(pixel(&frame, 96, 48, 32), BACKGROUND_RGB);
    assert_eq!(pixel(&frame, 96, 0, 0), BACKGROUND_RGB);
}

#[test]
fn bad_input_is_an_error_not_a_crash() {
    assert!(matches!(
        Renderer::new(0, 64),
        Err(RenderError::InvalidSize {
            width: 0,
            height: 64,
            ..
        })
    ));
    let mut renderer = Renderer::new(64, 32).unwrap();
    let mut short = vec![0u8; 64 * 32 * 3 - 1];
    let error = renderer.render(&Scene::default(), &mut short).unwrap_err();
    assert!(matches!(
        error,
        RenderError::OutputLength {
            expected: 6144,
            got: 6143,
            width: 64,
            height: 32
        }
    ));
    assert!(error.to_string().contains("6143"));
    let mut out = vec![0u8; 64 * 32 * 3];
    let mut bad_camera = top_camera();
    bad_camera.forward = [0.0; 3];
    let error = renderer
        .render(
            &Scene {
                geoms: vec![],
                camera: Some(bad_camera),
            },
            &mut out,
        )
        .unwrap_err();
    assert!(
        matches!(error, RenderError::InvalidCamera { .. }),
        "{error}"
    );
    bad_camera = top_camera();
    bad_camera.znear = 0.0;
    let error = renderer
        .render(
            &Scene {
                geoms: vec![],
                camera: Some(bad_camera),
            },
            &mut out,
        )
        .unwrap_err();
    assert!(
        matches!(error, RenderError::InvalidCamera { .. }),
        "{error}"
    );
    // The renderer still works after refusing bad input.
    renderer.render(&Scene::default(), &mut out).unwrap();
}

/// Vulkan (lavapipe) and GL (llvmpipe) draw the same picture, to rounding.
/// A backend this machine lacks is left out; at least one must work.
#[test]
fn vulkan_and_gl_agree() {
    let scene = render::bench::synthetic_scene(0.4);
    let frames: Vec<Vec<u8>> = [BackendChoice::Vulkan, BackendChoice::Gl]
        .into_iter()
        .filter_map(
            |backend| match Renderer::with_backend(SIZE, SIZE, backend) {
                Ok(mut renderer) => Some(render(&mut renderer, &scene)),
                Err(RenderError::NoAdapter { .. }) => None,
                Err(error) => panic!("{backend:?}: {error}"),
            },
        )
        .collect();
    assert!(!frames.is_empty(), "neither Vulkan nor GL has an adapter");
    if let [vulkan, gl] = &frames[..] {
        let differing = vulkan
            .iter()
            .zip(gl)
            .filter(|(a, b)| (i32::from(**a) - i32::from(**b)).abs() > 2)
            .count();
        // Edge pixels may round to the other side of a triangle.
        assert!(differing * 100 < vulkan.len(), "{differing} bytes differ");
    }
}
