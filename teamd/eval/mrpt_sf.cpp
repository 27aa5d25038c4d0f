// mrpt_sf: turn carmen2rawlog's observation-only rawlog into the Actions/SensoryFrame rawlog
// that rbpf-slam needs (specs/baselines.md §2.1-2.2; MRPT issue #678).
//
// carmen2rawlog writes, per laser line, one CObservationOdometry (the robot pose of the line)
// followed by one CObservation2DRangeScan. For each scan this writes the pair
// (CActionCollection{CActionRobotMovement2D(odo_k - odo_{k-1})}, CSensoryFrame{scan}), so
// rawlog step k is scan k of the CARMEN log. The first step carries a zero increment.
//
// Usage: mrpt_sf IN.rawlog OUT.rawlog [a1 a2 a3 a4 min_std_xy_m min_std_phi_deg]
// The optional numbers are TMotionModelOptions::TOptions_GaussianModel (MRPT's defaults if
// absent). Prints "mrpt_sf: <steps> steps, <odometry> odometry, <skipped> skipped" on success.
// Built by teamd.eval.slam.build_converter against Debian's libmrpt-obs-dev.

#include <mrpt/io/CFileGZInputStream.h>
#include <mrpt/io/CFileGZOutputStream.h>
#include <mrpt/obs/CActionCollection.h>
#include <mrpt/obs/CActionRobotMovement2D.h>
#include <mrpt/obs/CObservation2DRangeScan.h>
#include <mrpt/obs/CObservationOdometry.h>
#include <mrpt/obs/CRawlog.h>
#include <mrpt/obs/CSensoryFrame.h>
#include <mrpt/poses/CPose2D.h>
#include <mrpt/serialization/CArchive.h>

#include <cstdio>
#include <cstdlib>
#include <exception>
#include <optional>

using mrpt::obs::CActionCollection;
using mrpt::obs::CActionRobotMovement2D;
using mrpt::obs::CObservation;
using mrpt::obs::CObservation2DRangeScan;
using mrpt::obs::CObservationOdometry;
using mrpt::obs::CRawlog;
using mrpt::obs::CSensoryFrame;
using mrpt::poses::CPose2D;

int main(int argc, char** argv)
{
	if (argc != 3 && argc != 9)
	{
		std::fprintf(
			stderr,
			"usage: %s IN.rawlog OUT.rawlog [a1 a2 a3 a4 min_std_xy_m min_std_phi_deg]\n",
			argv[0]);
		return 2;
	}
	try
	{
		CActionRobotMovement2D::TMotionModelOptions motion;
		motion.modelSelection = CActionRobotMovement2D::mmGaussian;
		if (argc == 9)
		{
			auto& g = motion.gaussianModel;
			g.a1 = std::atof(argv[3]);
			g.a2 = std::atof(argv[4]);
			g.a3 = std::atof(argv[5]);
			g.a4 = std::atof(argv[6]);
			g.minStdXY = std::atof(argv[7]);
			g.minStdPHI = mrpt::DEG2RAD(std::atof(argv[8]));
		}

		mrpt::io::CFileGZInputStream fin(argv[1]);
		auto in = mrpt::serialization::archiveFrom(fin);
		mrpt::io::CFileGZOutputStream fout(argv[2]);
		auto out = mrpt::serialization::archiveFrom(fout);

		CActionCollection::Ptr actions;
		CSensoryFrame::Ptr frame;
		CObservation::Ptr obs;
		size_t entry = 0;
		std::optional<CPose2D> pending, previous;
		size_t steps = 0, odometry = 0, skipped = 0;

		while (CRawlog::getActionObservationPairOrObservation(in, actions, frame, obs, entry))
		{
			if (!obs)
			{
				// Already an actions/SF rawlog: not what carmen2rawlog writes.
				++skipped;
				continue;
			}
			if (auto odo = std::dynamic_pointer_cast<CObservationOdometry>(obs))
			{
				pending = odo->odometry;
				++odometry;
				continue;
			}
			auto scan = std::dynamic_pointer_cast<CObservation2DRangeScan>(obs);
			if (!scan || !pending)
			{
				++skipped;
				continue;
			}
			// CPose2D's minus is the inverse composition: the increment in the previous frame.
			const CPose2D increment = previous ? (*pending - *previous) : CPose2D(0, 0, 0);
			CActionRobotMovement2D move;
			move.computeFromOdometry(increment, motion);
			move.timestamp = scan->timestamp;
			CActionCollection acts;
			acts.insert(move);
			CSensoryFrame sf;
			sf.insert(scan);
			out << acts << sf;
			previous = pending;
			++steps;
		}
		std::printf(
			"mrpt_sf: %zu steps, %zu odometry, %zu skipped\n", steps, odometry, skipped);
		return steps > 0 ? 0 : 1;
	}
	catch (const std::exception& e)
	{
		std::fprintf(stderr, "mrpt_sf: %s\n", e.what());
		return 1;
	}
}
