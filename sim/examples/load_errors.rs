//! Prints the errors for a missing file and an invalid document.
fn main() {
    println!(
        "{}",
        sim::Model::from_file(std::path::Path::new("/nonexistent/scene.xml")).unwrap_err()
    );
    println!(
        "{}",
        sim::Model::from_xml_str("broken.xml", "<mujoco><worldbody><body></mujoco>").unwrap_err()
    );
    println!(
        "{}",
        sim::Model::from_xml_str(
            "bad.xml",
            r#"<mujoco><worldbody><geom type="sphere" size="abc"/></worldbody></mujoco>"#
        )
        .unwrap_err()
    );
}
