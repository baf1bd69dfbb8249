// oneDNN's convolution alone, outside the model: the yardstick for
// `ramdepth_kernels::onednn` (BENCHMARKS.md, "Kernels and profiles", "oneDNN"
// and "Post-ops, folded BatchNorm and channels-last encoders"). Each figure
// includes the reorders from and to NCHW that the model also pays.
//
//   apt-get install libdnnl-dev g++
//   g++ -O2 tools/onednn_conv_bench.cpp -o /tmp/onednn_conv_bench -ldnnl && /tmp/onednn_conv_bench
//
// Not part of the build or the tests.
#include <oneapi/dnnl/dnnl.hpp>
#include <chrono>
#include <cstdio>
#include <vector>
using namespace dnnl;
using tag = memory::format_tag;
using dt = memory::data_type;
double now(){return std::chrono::duration<double>(std::chrono::steady_clock::now().time_since_epoch()).count();}
void run(int N,int C,int O,int H,int W,int K,bool any,bool bwd){
  engine eng(engine::kind::cpu,0); stream s(eng);
  int pad=K/2;
  memory::dims src{N,C,H,W}, wei{O,C,K,K}, bia{O}, dst{N,O,H,W};
  std::vector<float> a(N*C*H*W,0.5f), w(O*C*K*K,0.01f), b(O,0.1f), d(N*O*H*W), gd(N*O*H*W,1.f), ga(N*C*H*W), gw(O*C*K*K), gb(O);
  auto src_u=memory({src,dt::f32,tag::nchw},eng,a.data());
  auto wei_u=memory({wei,dt::f32,tag::oihw},eng,w.data());
  auto bia_u=memory({bia,dt::f32,tag::x},eng,b.data());
  auto dst_u=memory({dst,dt::f32,tag::nchw},eng,d.data());
  tag t= any? tag::any : tag::nchw; tag tw = any? tag::any: tag::oihw;
  auto cd=convolution_forward::desc(prop_kind::forward_training,algorithm::convolution_direct,
    {src,dt::f32,t},{wei,dt::f32,tw},{bia,dt::f32,tag::x},{dst,dt::f32,t},{1,1},{pad,pad},{pad,pad});
  auto pd=convolution_forward::primitive_desc(cd,eng);
  printf("impl %s\n", pd.impl_info_str());
  auto conv=convolution_forward(pd);
  double best=1e9;
  for(int r=0;r<6;r++){
    double t0=now();
    memory sm=src_u, wm=wei_u, dm=dst_u;
    if(pd.src_desc()!=src_u.get_desc()){ sm=memory(pd.src_desc(),eng); reorder(src_u,sm).execute(s,src_u,sm);}
    if(pd.weights_desc()!=wei_u.get_desc()){ wm=memory(pd.weights_desc(),eng); reorder(wei_u,wm).execute(s,wei_u,wm);}
    if(pd.dst_desc()!=dst_u.get_desc()){ dm=memory(pd.dst_desc(),eng);}
    conv.execute(s,{{DNNL_ARG_SRC,sm},{DNNL_ARG_WEIGHTS,wm},{DNNL_ARG_BIAS,bia_u},{DNNL_ARG_DST,dm}});
    if(dm!=dst_u) reorder(dm,dst_u).execute(s,dm,dst_u);
    s.wait();
    double t1=now(); if(r>0&&t1-t0<best)best=t1-t0;
  }
  double fl=2.0*N*C*O*K*K*H*W;
  printf("fwd N%d %d->%d %dx%d k%d any=%d: %.2f ms %.1f GFLOP/s\n",N,C,O,H,W,K,any,best*1e3,fl/best/1e9);
  if(!bwd) return;
  auto bdd=convolution_backward_data::desc(algorithm::convolution_direct,{src,dt::f32,t},{wei,dt::f32,tw},{dst,dt::f32,t},{1,1},{pad,pad},{pad,pad});
  auto bdpd=convolution_backward_data::primitive_desc(bdd,eng,pd);
  auto bwd_=convolution_backward_data(bdpd);
  auto bwdd=convolution_backward_weights::desc(algorithm::convolution_direct,{src,dt::f32,t},{wei,dt::f32,tw},{bia,dt::f32,tag::x},{dst,dt::f32,t},{1,1},{pad,pad},{pad,pad});
  auto bwpd=convolution_backward_weights::primitive_desc(bwdd,eng,pd);
  printf("bwd data %s / weights %s\n", bdpd.impl_info_str(), bwpd.impl_info_str());
  auto bww=convolution_backward_weights(bwpd);
  auto gd_u=memory({dst,dt::f32,tag::nchw},eng,gd.data());
  auto ga_u=memory({src,dt::f32,tag::nchw},eng,ga.data());
  auto gw_u=memory({wei,dt::f32,tag::oihw},eng,gw.data());
  auto gb_u=memory({bia,dt::f32,tag::x},eng,gb.data());
  best=1e9;
  for(int r=0;r<6;r++){
    double t0=now();
    memory gdm=gd_u, sm=src_u, wm=wei_u, gam=ga_u, gwm=gw_u;
    if(bdpd.diff_dst_desc()!=gd_u.get_desc()){ gdm=memory(bdpd.diff_dst_desc(),eng); reorder(gd_u,gdm).execute(s,gd_u,gdm);}
    if(bdpd.weights_desc()!=wei_u.get_desc()){ wm=memory(bdpd.weights_desc(),eng); reorder(wei_u,wm).execute(s,wei_u,wm);}
    if(bdpd.diff_src_desc()!=ga_u.get_desc()){ gam=memory(bdpd.diff_src_desc(),eng);}
    bwd_.execute(s,{{DNNL_ARG_DIFF_DST,gdm},{DNNL_ARG_WEIGHTS,wm},{DNNL_ARG_DIFF_SRC,gam}});
    if(gam!=ga_u) reorder(gam,ga_u).execute(s,gam,ga_u);
    memory gdm2=gd_u;
    if(bwpd.diff_dst_desc()!=gd_u.get_desc()){ gdm2=memory(bwpd.diff_dst_desc(),eng); reorder(gd_u,gdm2).execute(s,gd_u,gdm2);}
    if(bwpd.src_desc()!=src_u.get_desc()){ sm=memory(bwpd.src_desc(),eng); reorder(src_u,sm).execute(s,src_u,sm);}
    if(bwpd.diff_weights_desc()!=gw_u.get_desc()){ gwm=memory(bwpd.diff_weights_desc(),eng);}
    bww.execute(s,{{DNNL_ARG_DIFF_DST,gdm2},{DNNL_ARG_SRC,sm},{DNNL_ARG_DIFF_WEIGHTS,gwm},{DNNL_ARG_DIFF_BIAS,gb_u}});
    if(gwm!=gw_u) reorder(gwm,gw_u).execute(s,gwm,gw_u);
    s.wait();
    double t1=now(); if(r>0&&t1-t0<best)best=t1-t0;
  }
  printf("bwd (data+weights) %.2f ms %.1f GFLOP/s\n",best*1e3,2*fl/best/1e9);
}
int main(){
  run(5,64,64,192,256,3,true,false);
  run(5,64,64,192,256,3,false,false);
  run(1,256,192,48,64,3,true,true);
  run(1,256,192,48,64,3,false,true);
  run(1,384,384,48,64,3,true,true);
  run(5,64,64,128,160,3,true,true);
  run(1,257,256,32,40,3,true,true);
}
