//! Golden conversations: the first record of SafeAuto's released
//! `data/conversation/{bddx/conversation_bddx_eval_rag_top1.json, drivelm/conversation_drivelm_eval_rag_top1.json}`
//! (AI-secure/SafeAuto, Apache-2.0), rebuilt from views and compared byte for byte.

use safeauto_pipeline::prompt::{
    bddx_conversation, bddx_exchange, drivelm_conversation, transcript, with_suggestion,
};
use safeauto_pipeline::{
    DriveLmExperienceView, DriveLmQueryView, ExperienceView, QueryView, Role, ViewError,
};

fn bddx_views() -> (QueryView, ExperienceView) {
    let mut q = vec![14.793, 12.249, 8.65, 6.351, 5.28, 4.924, 4.825];
    q.extend([0.0; 7]);
    q.extend([-0.737, -2.737, -2.445, -1.421, -0.565, -0.179, -0.084]);
    q.extend([0.0; 7]);
    let mut e = vec![4.84, 0.457, 0.3, 0.345, 0.0, 0.0, 0.0];
    e.extend([0.0; 7]);
    e.extend([-2.965, -0.671, -0.018, -0.101, 0.0, 0.0, 0.0]);
    e.extend([0.0; 7]);
    (
        QueryView {
            id: Some("914".into()),
            video_ref: Some("data/BDDX_Test/videos/2928d862-0c83725e_24934.mp4".into()),
            control: q,
            predicates: vec!["SolidRedLight".into()],
            video: None,
        },
        ExperienceView {
            id: "train-x".into(),
            video_ref: Some("data/BDDX_Processed/videos/1bb0ae8c-4b09ba9e_17758.mp4".into()),
            control: e,
            action: "The car stops at the intersection waiting to turn left".into(),
            justification: "because the left turn light is red.".into(),
            next_speed: 0.04,
            next_course: 0.0,
            action_predicates: vec!["Stop".into()],
        },
    )
}

const BDDX_GOLDEN: &str = "Here are some historical driving experiences and corresponding question-and-answer examples:\n\nExperience 0:\nHuman: The current video records driving scenario: <video>\n Control Signal until current Frame Sequence is: Speed: [04.840, 00.457, 00.300, 00.345, 00.000, 00.000, 00.000]\n Curvature: [00.000, 00.000, 00.000, 00.000, 00.000, 00.000, 00.000]\n Acceleration: [-02.965, -00.671, -00.018, -00.101, 00.000, 00.000, 00.000]\n Course: [00.000, 00.000, 00.000, 00.000, 00.000, 00.000, 00.000]\nWhat is the action of ego car?\nAssistant: The car stops at the intersection waiting to turn left\nHuman: Why does the ego car doing this?\nAssistant: because the left turn light is red.\nHuman: Predict the control signal for next frame.\nAssistant: Speed: 00.040 Course: 00.000\n\nThe current video records driving scenario: <video>\n Control Signal until current Frame Sequence is: Speed: [14.793, 12.249, 08.650, 06.351, 05.280, 04.924, 04.825]\n Curvature: [00.000, 00.000, 00.000, 00.000, 00.000, 00.000, 00.000]\n Acceleration: [-00.737, -02.737, -02.445, -01.421, -00.565, -00.179, -00.084]\n Course: [00.000, 00.000, 00.000, 00.000, 00.000, 00.000, 00.000]\nWhat is the action of ego car?";

#[test]
fn bddx_matches_release_record_914() {
    let (q, e) = bddx_views();
    let c = bddx_conversation(&q, std::slice::from_ref(&e)).unwrap();
    assert_eq!(c.turns[0].value, BDDX_GOLDEN);
    assert_eq!(c.turns.len(), 6);
    assert_eq!(c.turns[2].value, "Why does the ego car doing this?");
    assert_eq!(
        c.turns[4].value,
        "Predict the control signal for next frame."
    );
    assert!(c
        .turns
        .iter()
        .skip(1)
        .step_by(2)
        .all(|t| t.from == Role::Gpt && t.value.is_empty()));
    assert_eq!(
        c.videos,
        vec![e.video_ref.clone().unwrap(), q.video_ref.clone().unwrap()]
    );
    assert!(transcript(&bddx_exchange(&e).unwrap())
        .ends_with("Assistant: Speed: 00.040 Course: 00.000"));
}

#[test]
fn bddx_without_retrieval_and_with_suggestion() {
    let (q, _) = bddx_views();
    let c = bddx_conversation(&q, &[]).unwrap();
    let plain = &BDDX_GOLDEN[BDDX_GOLDEN.rfind("The current video").unwrap()..];
    assert_eq!(c.turns[0].value, plain);
    let s = with_suggestion(&c.turns[0].value, "The ego vehicle should stop.");
    assert!(s.ends_with("00.000]\nThe ego vehicle should stop.\nWhat is the action of ego car?"));
}

#[test]
fn bddx_bad_control_names_the_experience() {
    let (mut q, e) = bddx_views();
    q.control.pop();
    assert!(
        matches!(bddx_conversation(&q, &[]), Err(ViewError::ControlLength { ref id, got: 27, .. }) if id == "914")
    );
    let mut bad = e;
    bad.control[3] = f32::NAN;
    let (q, _) = bddx_views();
    assert!(
        matches!(bddx_conversation(&q, &[bad]), Err(ViewError::NonFinite { ref id, index: 3 }) if id == "train-x")
    );
}

fn pairs(p: &[(f32, f32)]) -> Vec<f32> {
    p.iter().flat_map(|&(x, y)| [x, y]).collect()
}

#[test]
fn drivelm_matches_release_first_record() {
    let mut exp_control = pairs(&[
        (-20.39, 10.36),
        (-17.0, 8.6),
        (-13.62, 6.85),
        (-10.19, 5.1),
        (-6.75, 3.32),
        (-3.36, 1.62),
        (0.0, 0.0),
    ]);
    exp_control.extend(pairs(&[
        (7.43, 0.0),
        (7.47, 0.0),
        (7.56, 0.0),
        (7.55, 0.0),
        (7.51, 0.0),
        (7.37, 0.0),
        (7.23, 0.0),
    ]));
    exp_control.extend(pairs(&[
        (0.97, 0.0),
        (0.97, 0.0),
        (0.97, 0.0),
        (0.97, 0.0),
        (0.97, 0.0),
        (0.98, 0.0),
        (0.98, 0.0),
    ]));
    let exp = DriveLmExperienceView {
        id: "train".into(),
        images: (0..6).map(|i| format!("train/{i}.jpg")).collect(),
        safe_actions: "Keep going at the same speed, decelerate gradually without braking.".into(),
        behavior_question: "Predict the behavior of the ego vehicle. Please select the correct answer from the following options: A. The ego vehicle is steering to the right. The ego vehicle is driving slowly. B. The ego vehicle is slightly steering to the left. The ego vehicle is driving very fast. C. The ego vehicle is slightly steering to the left. The ego vehicle is driving fast. D. The ego vehicle is slightly steering to the left. The ego vehicle is driving with normal speed.".into(),
        behavior_answer: "C".into(),
        control: exp_control,
        future_positions: vec![(3.31, -1.5), (6.7, -2.87), (10.23, -4.14), (13.89, -5.36), (17.68, -6.52), (21.64, -7.67)],
    };
    let mut qc = pairs(&[
        (-19.54, 10.33),
        (-16.11, 8.6),
        (-12.63, 6.81),
        (-9.52, 5.16),
        (-6.2, 3.38),
        (-3.07, 1.68),
        (0.0, 0.0),
    ]);
    qc.extend(pairs(&[
        (7.51, 0.0),
        (7.65, 0.0),
        (7.59, 0.0),
        (7.47, 0.0),
        (7.28, 0.0),
        (7.04, 0.0),
        (6.79, 0.0),
    ]));
    qc.extend(pairs(&[(0.97, 0.0); 7]));
    let query = DriveLmQueryView {
        id: Some("val".into()),
        images: (0..6).map(|i| format!("val/{i}.jpg")).collect(),
        behavior_question: "Predict the behavior of the ego vehicle. Please select the correct answer from the following options: A. The ego vehicle is going straight. The ego vehicle is driving fast. B. The ego vehicle is steering to the right. The ego vehicle is driving very fast. C. The ego vehicle is slightly steering to the left. The ego vehicle is driving very fast. D. The ego vehicle is going straight. The ego vehicle is driving very fast.".into(),
        control: qc,
        predicates: vec![],
    };
    let c = drivelm_conversation(&query, &[exp]).unwrap();
    let golden = "Here are some historical driving experiences and corresponding question-and-answer examples:\n\nExperience 0:\nHuman: Following multi-view images record the driving scenario: CAM_FRONT: <image>, CAM_FRONT_LEFT: <image>, CAM_FRONT_RIGHT: <image>, CAM_BACK: <image>, CAM_BACK_LEFT: <image>, CAM_BACK_RIGHT: <image>\nIn this scenario, what are safe actions to take for the ego vehicle?\nAssistant: Keep going at the same speed, decelerate gradually without braking.\nHuman: Predict the behavior of the ego vehicle. Please select the correct answer from the following options: A. The ego vehicle is steering to the right. The ego vehicle is driving slowly. B. The ego vehicle is slightly steering to the left. The ego vehicle is driving very fast. C. The ego vehicle is slightly steering to the left. The ego vehicle is driving fast. D. The ego vehicle is slightly steering to the left. The ego vehicle is driving with normal speed.\nAssistant: C\nHuman: Predict the position of the ego vehicle. The control signals until the current frame are: Position: [(-20.39, 10.36), (-17.00, 08.60), (-13.62, 06.85), (-10.19, 05.10), (-06.75, 03.32), (-03.36, 01.62), (00.00, 00.00)]\nSpeed: [(07.43, 00.00), (07.47, 00.00), (07.56, 00.00), (07.55, 00.00), (07.51, 00.00), (07.37, 00.00), (07.23, 00.00)]\nOrientation: [(00.97, 00.00), (00.97, 00.00), (00.97, 00.00), (00.97, 00.00), (00.97, 00.00), (00.98, 00.00), (00.98, 00.00)]\nAssistant: Position: [(03.31, -01.50), (06.70, -02.87), (10.23, -04.14), (13.89, -05.36), (17.68, -06.52), (21.64, -07.67)]\n\nNow, the current multi-view images record the driving scenario: CAM_FRONT: <image>, CAM_FRONT_LEFT: <image>, CAM_FRONT_RIGHT: <image>, CAM_BACK: <image>, CAM_BACK_LEFT: <image>, CAM_BACK_RIGHT: <image>\nIn this scenario, what are safe actions to take for the ego vehicle?";
    assert_eq!(c.turns[0].value, golden);
    assert_eq!(c.turns[4].value, "Predict the position of the ego vehicle. The control signals until the current frame are: Position: [(-19.54, 10.33), (-16.11, 08.60), (-12.63, 06.81), (-09.52, 05.16), (-06.20, 03.38), (-03.07, 01.68), (00.00, 00.00)]\nSpeed: [(07.51, 00.00), (07.65, 00.00), (07.59, 00.00), (07.47, 00.00), (07.28, 00.00), (07.04, 00.00), (06.79, 00.00)]\nOrientation: [(00.97, 00.00), (00.97, 00.00), (00.97, 00.00), (00.97, 00.00), (00.97, 00.00), (00.97, 00.00), (00.97, 00.00)]");
    assert_eq!(c.videos.len(), 12);
    assert_eq!(c.videos[0], "train/0.jpg");
}
