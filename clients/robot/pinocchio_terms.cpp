// Pinocchio's algorithms on CasADi's SX: the arm model's per-cycle terms as one CasADi function.
//
// Reads a serial arm (gravity, joints, the grasp frame) as whitespace-separated numbers on stdin, runs the
// same Pinocchio calls as clients/robot/arm_model.py's ArmModel.update (computeAllTerms, then the grasp
// frame's placement, Jacobian and classical acceleration in LOCAL_WORLD_ALIGNED axes) on symbols q and v,
// and writes the serialized function terms(q, v) -> [pose 16 | J 36 | Jdot v 6 | M 36 | b 6] (matrices row
// by row; ArmModel's TERMS layout) on stdout. Built and run by clients/robot/pinocchio_graph.py.
//
// Input: gx gy gz, njoints, then per joint: parent type(0 RX, 1 RY, 2 RZ, 3 unaligned) ax ay az,
// placement R (9, row by row) p (3), mass, lever (3), rotational inertia about the centre of mass (9, row
// by row); then the armature (nv, added to M's diagonal by the CRBA); then the grasp frame: parent joint,
// placement R (9) p (3).
#include <pinocchio/autodiff/casadi.hpp>
#include <pinocchio/multibody.hpp>
#include <pinocchio/algorithm/compute-all-terms.hpp>
#include <pinocchio/algorithm/frames.hpp>

#include <iostream>
#include <stdexcept>

namespace pinocchio
{
  // Only revolute joints (and the composite and mimic joints the model's code refers to): a fraction of the
  // default collection's 25 joint types, so this file compiles in well under a minute.
  template<typename _Scalar, int _Options>
  struct JointCollectionRevoluteTpl : JointCollectionDefaultTpl<_Scalar, _Options>
  {
    typedef JointCollectionDefaultTpl<_Scalar, _Options> Base;
    typedef JointModelCompositeTpl<_Scalar, _Options, JointCollectionRevoluteTpl> JointModelComposite;
    typedef JointModelMimicTpl<_Scalar, _Options, JointCollectionRevoluteTpl> JointModelMimic;
    typedef JointDataCompositeTpl<_Scalar, _Options, JointCollectionRevoluteTpl> JointDataComposite;
    typedef JointDataMimicTpl<_Scalar, _Options, JointCollectionRevoluteTpl> JointDataMimic;
    typedef boost::variant<
      typename Base::JointModelRX, typename Base::JointModelRY, typename Base::JointModelRZ,
      typename Base::JointModelRevoluteUnaligned, boost::recursive_wrapper<JointModelComposite>,
      boost::recursive_wrapper<JointModelMimic>>
      JointModelVariant;
    typedef boost::variant<
      typename Base::JointDataRX, typename Base::JointDataRY, typename Base::JointDataRZ,
      typename Base::JointDataRevoluteUnaligned, boost::recursive_wrapper<JointDataComposite>,
      boost::recursive_wrapper<JointDataMimic>>
      JointDataVariant;
  };
} // namespace pinocchio

typedef casadi::SX SX;
typedef pinocchio::JointCollectionRevoluteTpl<SX, 0> Joints;
typedef pinocchio::ModelTpl<SX, 0, pinocchio::JointCollectionRevoluteTpl> Model;
typedef pinocchio::DataTpl<SX, 0, pinocchio::JointCollectionRevoluteTpl> Data;
typedef pinocchio::SE3Tpl<SX, 0> SE3;
typedef Eigen::Matrix<SX, 3, 1> Vector3;
typedef Eigen::Matrix<SX, 3, 3> Matrix3;

static double next(std::istream & in)
{
  double value;
  if (!(in >> value))
    throw std::runtime_error("the arm description ended early or holds something that is not a number");
  return value;
}

static Vector3 vector3(std::istream & in)
{
  Vector3 v;
  for (int i = 0; i < 3; ++i)
    v[i] = next(in);
  return v;
}

static Matrix3 matrix3(std::istream & in)
{
  Matrix3 m;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      m(i, j) = next(in);
  return m;
}

static SE3 placement(std::istream & in)
{
  Matrix3 rotation = matrix3(in);
  Vector3 translation = vector3(in);
  return SE3(rotation, translation);
}

static Joints::JointModelVariant joint(int type, const Vector3 & axis)
{
  switch (type)
  {
  case 0:
    return Joints::JointModelRX();
  case 1:
    return Joints::JointModelRY();
  case 2:
    return Joints::JointModelRZ();
  case 3:
    return Joints::JointModelRevoluteUnaligned(axis);
  }
  throw std::runtime_error("joint type must be 0 (RX), 1 (RY), 2 (RZ) or 3 (revolute about an axis)");
}

int main()
{
  try
  {
    std::istream & in = std::cin;
    Model model;
    model.gravity.linear(vector3(in));
    const int njoints = static_cast<int>(next(in));
    for (int k = 1; k <= njoints; ++k)
    {
      const auto parent = static_cast<pinocchio::JointIndex>(next(in));
      const int type = static_cast<int>(next(in));
      const Vector3 axis = vector3(in);
      const SE3 joint_placement = placement(in);
      const SX mass = next(in);
      const Vector3 lever = vector3(in);
      const Matrix3 rotational = matrix3(in);
      const auto id = model.addJoint(parent, joint(type, axis), joint_placement, "joint" + std::to_string(k));
      model.appendBodyToJoint(id, pinocchio::InertiaTpl<SX, 0>(mass, lever, rotational));
    }
    for (int i = 0; i < model.nv; ++i)
      model.armature[i] = next(in);
    const auto frame_parent = static_cast<pinocchio::JointIndex>(next(in));
    const SE3 frame_placement = placement(in);
    const auto frame = model.addFrame(
      pinocchio::FrameTpl<SX, 0>("grasp", frame_parent, frame_placement, pinocchio::OP_FRAME));

    Data data(model);
    const SX q = SX::sym("q", model.nq), v = SX::sym("v", model.nv);
    Eigen::Matrix<SX, Eigen::Dynamic, 1> q_e(model.nq), v_e(model.nv);
    for (int i = 0; i < model.nq; ++i)
      q_e[i] = q(i);
    for (int i = 0; i < model.nv; ++i)
      v_e[i] = v(i);

    pinocchio::computeAllTerms(model, data, q_e, v_e);
    const auto & pose = pinocchio::updateFramePlacement(model, data, frame);
    Eigen::Matrix<SX, 6, Eigen::Dynamic> jacobian(6, model.nv);
    jacobian.setZero();
    pinocchio::getFrameJacobian(model, data, frame, pinocchio::LOCAL_WORLD_ALIGNED, jacobian);
    const auto acceleration =
      pinocchio::getFrameClassicalAcceleration(model, data, frame, pinocchio::LOCAL_WORLD_ALIGNED);

    std::vector<SX> terms;
    const Eigen::Matrix<SX, 4, 4> homogeneous = pose.toHomogeneousMatrix();
    for (int i = 0; i < 4; ++i)
      for (int j = 0; j < 4; ++j)
        terms.push_back(homogeneous(i, j));
    for (int i = 0; i < 6; ++i)
      for (int j = 0; j < model.nv; ++j)
        terms.push_back(jacobian(i, j));
    for (int i = 0; i < 6; ++i)
      terms.push_back(acceleration.toVector()[i]);
    for (int i = 0; i < model.nv; ++i) // the upper triangle is what the CRBA fills; M is symmetric
      for (int j = 0; j < model.nv; ++j)
        terms.push_back(i <= j ? data.M(i, j) : data.M(j, i));
    for (int i = 0; i < model.nv; ++i)
      terms.push_back(data.nle[i]);

    casadi::Function function("pinocchio_terms", {q, v}, {SX::vertcat(terms)}, {"q", "v"}, {"terms"});
    std::cout << function.serialize() << std::endl;
    return 0;
  }
  catch (const std::exception & error)
  {
    std::cerr << "pinocchio_terms: " << error.what() << std::endl;
    return 1;
  }
}
