// An OpenIGTLink peer built on the reference C++ library (Debian's libopenigtlink-dev), so that the
// tests check PIN's bridge against an implementation that is not PIN's and not pyigtl.
//
//   igtl_peer receive HOST PORT SECONDS   connect, print each message as one JSON line on stdout
//   igtl_peer target  HOST PORT X Y Z transform|point
//                                         send one PlannedTarget (RAS, mm), stay connected 1 s
//
// Every message received is unpacked with its CRC checked; one that fails prints "crc_error".
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>
#include <thread>

#include "igtlClientSocket.h"
#include "igtlMessageHeader.h"
#include "igtlPointMessage.h"
#include "igtlPolyDataMessage.h"
#include "igtlStringMessage.h"
#include "igtlTransformMessage.h"

static std::string json_string(const std::string& s) {
  std::string out = "\"";
  for (char c : s) {
    if (c == '"' || c == '\\') out += '\\';
    if (static_cast<unsigned char>(c) < 0x20) continue;
    out += c;
  }
  return out + "\"";
}

template <class M>
static bool unpack(igtl::Socket* socket, igtl::MessageHeader::Pointer& header, typename M::Pointer& msg) {
  msg = M::New();
  msg->SetMessageHeader(header);
  msg->AllocatePack();
  socket->Receive(msg->GetPackBodyPointer(), msg->GetPackBodySize());
  return (msg->Unpack(1) & igtl::MessageHeader::UNPACK_BODY) != 0;
}

static int receive(const char* host, int port, double seconds) {
  igtl::ClientSocket::Pointer socket = igtl::ClientSocket::New();
  if (socket->ConnectToServer(host, port) != 0) {
    std::fprintf(stderr, "cannot connect to %s:%d\n", host, port);
    return 2;
  }
  socket->SetReceiveTimeout(200);
  auto end = std::chrono::steady_clock::now() + std::chrono::duration<double>(seconds);
  igtl::MessageHeader::Pointer header = igtl::MessageHeader::New();
  while (std::chrono::steady_clock::now() < end) {
    header->InitPack();
    bool timeout = false;
    int r = socket->Receive(header->GetPackPointer(), header->GetPackSize(), timeout);
    if (timeout) continue;
    if (r == 0) break;
    if (r != header->GetPackSize()) continue;
    header->Unpack();
    igtlUint32 sec = 0, nsec = 0;
    igtl::TimeStamp::Pointer ts = igtl::TimeStamp::New();
    header->GetTimeStamp(ts);
    ts->GetTimeStamp(&sec, &nsec);
    auto now_ns = std::chrono::duration_cast<std::chrono::nanoseconds>(
        std::chrono::system_clock::now().time_since_epoch()).count();
    std::string type = header->GetDeviceType(), device = header->GetDeviceName();
    std::printf("{\"type\":%s,\"device\":%s,\"sec\":%u,\"nsec\":%u,\"recv_ns\":%lld", json_string(type).c_str(),
                json_string(device).c_str(), sec, nsec, static_cast<long long>(now_ns));
    bool ok = true;
    if (type == "TRANSFORM") {
      igtl::TransformMessage::Pointer msg;
      ok = unpack<igtl::TransformMessage>(socket, header, msg);
      igtl::Matrix4x4 m;
      msg->GetMatrix(m);
      std::printf(",\"matrix\":[");
      for (int i = 0; i < 4; ++i)
        for (int j = 0; j < 4; ++j) std::printf("%s%.9g", (i || j) ? "," : "", m[i][j]);
      std::printf("]");
    } else if (type == "STRING") {
      igtl::StringMessage::Pointer msg;
      ok = unpack<igtl::StringMessage>(socket, header, msg);
      std::printf(",\"string\":%s", json_string(msg->GetString()).c_str());
    } else if (type == "POLYDATA") {
      igtl::PolyDataMessage::Pointer msg;
      ok = unpack<igtl::PolyDataMessage>(socket, header, msg);
      std::printf(",\"points\":[");
      igtl::PolyDataPointArray::Pointer points = msg->GetPoints();
      int n = points.IsNotNull() ? points->GetNumberOfPoints() : 0;
      for (int i = 0; i < n; ++i) {
        igtlFloat32 p[3];
        points->GetPoint(i, p);
        std::printf("%s[%.9g,%.9g,%.9g]", i ? "," : "", p[0], p[1], p[2]);
      }
      std::printf("],\"lines\":%d", msg->GetLines() != nullptr ? static_cast<int>(msg->GetLines()->GetNumberOfCells()) : 0);
    } else {
      socket->Skip(header->GetBodySizeToRead(), 0);
    }
    std::printf(",\"crc_ok\":%s}\n", ok ? "true" : "false");
    std::fflush(stdout);
  }
  socket->CloseSocket();
  return 0;
}

static int send_target(const char* host, int port, float x, float y, float z, const std::string& kind) {
  igtl::ClientSocket::Pointer socket = igtl::ClientSocket::New();
  if (socket->ConnectToServer(host, port) != 0) {
    std::fprintf(stderr, "cannot connect to %s:%d\n", host, port);
    return 2;
  }
  if (kind == "transform") {
    igtl::TransformMessage::Pointer msg = igtl::TransformMessage::New();
    msg->SetDeviceName("PlannedTarget");
    igtl::Matrix4x4 m;
    igtl::IdentityMatrix(m);
    m[0][3] = x;
    m[1][3] = y;
    m[2][3] = z;
    msg->SetMatrix(m);
    msg->Pack();
    socket->Send(msg->GetPackPointer(), msg->GetPackSize());
  } else {
    igtl::PointMessage::Pointer msg = igtl::PointMessage::New();
    msg->SetDeviceName("PlannedTarget");
    igtl::PointElement::Pointer point = igtl::PointElement::New();
    point->SetName("target");
    point->SetGroupName("GROUP_0");
    point->SetPosition(x, y, z);
    msg->AddPointElement(point);
    msg->Pack();
    socket->Send(msg->GetPackPointer(), msg->GetPackSize());
  }
  std::this_thread::sleep_for(std::chrono::seconds(1));
  socket->CloseSocket();
  std::printf("sent\n");
  return 0;
}

int main(int argc, char** argv) {
  if (argc == 5 && std::strcmp(argv[1], "receive") == 0) return receive(argv[2], std::atoi(argv[3]), std::atof(argv[4]));
  if (argc == 8 && std::strcmp(argv[1], "target") == 0)
    return send_target(argv[2], std::atoi(argv[3]), std::atof(argv[4]), std::atof(argv[5]), std::atof(argv[6]), argv[7]);
  std::fprintf(stderr, "usage: igtl_peer receive HOST PORT SECONDS | target HOST PORT X Y Z transform|point\n");
  return 2;
}
